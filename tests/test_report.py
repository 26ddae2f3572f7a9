"""`evoctl report`: normalised scores (appendix H), the Table 3-5 layout, the evaluation cache and the plots.

The fixture trains three tiny runs once per module (random, pd_position, evocontrol: JAX compilation is most of
the time) and writes one report; the other tests read it back, or build groups from hand-made returns (pooling
of seeds, the choice of the best baseline, Kp tables)."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np
import pytest

from evoctl.config import load_config
from evoctl.eval import report as rep
from evoctl.eval.cache import RunEval
from evoctl.eval.stats import ci95, normalized_score
from evoctl.eval.plots import learning_curve, mean_curve
from evoctl.eval.tables import Group, build_tables, group_key, group_row, normalize_returns, table_markdown

TINY = "configs/tiny.yaml"
FIXTURE_RUNS = {
    "random-s0": ["method=random"],
    "pd_position-s0": ["method=pd_position", "ppo.total_steps=1024"],
    # configs/tiny.yaml's own sizes: the programs other test files compile, so the test cache has them
    "evocontrol-full_state-s0": ["method=evocontrol", "variant=full_state"],
}


def tiny(*overrides):
    return load_config(TINY, ["control.episode_steps=96", "eval.episodes=8", *overrides])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from evoctl.training import Run

    root = tmp_path_factory.mktemp("runs")
    dirs = {}
    for name, overrides in FIXTURE_RUNS.items():
        run = Run.create(root / name, tiny(*overrides))
        run.train()
        dirs[name] = run.dir
    return dirs


@pytest.fixture(scope="module")
def report(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "out"
    assert rep.write_report(list(runs.values()), out) == out
    return out, json.loads((out / "report.json").read_text())


def rows_by_label(table):
    return {r["label"]: r for r in table["rows"]}


# --- the score, on hand-made numbers ----------------------------------------------------------------------------
def test_normalized_score_math():
    assert normalized_score(-3.0, -3.0, -1.0) == 0.0
    assert normalized_score(-1.0, -3.0, -1.0) == 100.0
    assert normalized_score(0.0, -3.0, -1.0) == pytest.approx(150.0)
    assert normalized_score(-2.0, -3.0, -1.0) == pytest.approx(50.0)
    assert normalized_score(-5.0, -3.0, -1.0) == pytest.approx(-100.0)
    assert normalized_score(1.0, 2.0, 2.0) == 0.0  # degenerate span
    norm = normalize_returns([-3.0, -2.0, -1.0, 0.0], -3.0, -1.0)
    np.testing.assert_allclose(norm, [0.0, 50.0, 100.0, 150.0])
    assert ci95(norm) == pytest.approx(1.959963984540054 * np.std(norm, ddof=1) / 2.0)


def fake_run(returns, *overrides):
    cfg = tiny(*overrides)
    return RunEval(Path(f"/nonexistent/{'-'.join(overrides)}"), cfg, "ckpt-00000001.parquet", len(returns),
                   cfg.eval.seed, np.asarray(returns, np.float64), {"phase": "done"}, None, True)


def fake_groups(runs):
    groups = {}
    for r in runs:
        k = group_key(r.cfg)
        groups.setdefault(k, Group(*k)).runs.append(r)
    return groups


def test_references_pick_the_best_non_evocontrol_baseline_and_pool_seeds():
    runs = [
        fake_run([-4.0, -4.0], "method=random"),
        fake_run([-2.0, -3.0], "method=pd_position"),  # mean -2.5
        fake_run([-1.0, -2.0], "method=pd_position", "seed=1"),  # pooled with seed 0: mean -2.0
        fake_run([-3.0, -3.5], "method=torque_lf"),
        fake_run([0.0, 0.0], "method=evocontrol"),  # never the 100 reference, even when best
    ]
    (t,) = build_tables(fake_groups(runs), per_kp=False)
    ref = t["ref"]
    assert ref["normalized"] and ref["random_return"] == -4.0
    assert ref["best_baseline"]["method"] == "pd_position" and ref["best_baseline"]["mean_return"] == -2.0
    rows = {r["label"]: r for r in (group_row(g, ref) for g in t["groups"])}
    assert rows["Fixed Cont. - Random"]["R"] == 0.0
    assert rows["Fixed Cont. - PD Position"]["R"] == pytest.approx(100.0)
    assert rows["Fixed Cont. - PD Position"]["seeds"] == 2 and rows["Fixed Cont. - PD Position"]["episodes"] == 4
    # per-return normalisation, then mean +- ci95 (returns -2,-3,-1,-2 -> 100, 50, 150, 100)
    assert rows["Fixed Cont. - PD Position"]["R_ci95"] == pytest.approx(ci95([100.0, 50.0, 150.0, 100.0]))
    assert rows["EvoControl (Full State)"]["R"] == pytest.approx(200.0)
    assert [g.method for g in t["groups"]] == ["pd_position", "random", "torque_lf", "evocontrol"]


def test_training_ablations_are_rows_of_their_own_and_never_a_reference():
    runs = [
        fake_run([-4.0, -4.0], "method=random"),
        fake_run([-2.0, -2.0], "method=pd_position"),
        fake_run([-1.0, -1.0], "method=pd_position", "high_level=pgpe"),  # best, but J.8's: not the 100 point
        fake_run([-1.5, -1.5], "method=pd_position", "budget=sequential_steps", "budget_pop_size=8"),
        fake_run([0.0, 0.0], "method=evocontrol"),
        fake_run([-3.0, -3.0], "method=evocontrol", "low_level=ppo"),
        fake_run([-3.5, -3.5], "method=evocontrol", "low_level=ppo", "high_level=pgpe"),
    ]
    groups = fake_groups(runs)
    assert len(groups) == len(runs)  # no ablation pooled with the plain method's runs
    (t,) = build_tables(groups, per_kp=False)
    assert t["ref"]["best_baseline"]["label"] == "Fixed Cont. - PD Position"
    rows = [group_row(g, t["ref"]) for g in t["groups"]]
    assert [r["label"] for r in rows] == [
        "Fixed Cont. - PD Position", "Fixed Cont. - PD Position, rho by PGPE (J.8)",
        "Fixed Cont. - PD Position, sequential-step budget (J.3.2)", "Fixed Cont. - Random",
        "EvoControl (Full State)", "EvoControl (Full State), beta by PPO (J.1)",
        "EvoControl (Full State), beta by PPO (J.1), rho by PGPE (J.8)"]
    by_label = {r["label"]: r for r in rows}
    assert by_label["EvoControl (Full State), beta by PPO (J.1)"]["R"] == pytest.approx(50.0)
    assert by_label["EvoControl (Full State), beta by PPO (J.1)"]["ablations"] == ["low_level=ppo"]
    assert len({g.slug for g in t["groups"]}) == len(runs)  # file names of per-row figures stay apart


def test_kp_tables_share_the_kp_free_baselines_and_one_normalisation():
    runs = [
        fake_run([-4.0], "method=random"),
        fake_run([-1.0], "method=pd_position", "control.kp=10"),
        fake_run([-3.0], "method=pd_position", "control.kp=0.1"),
        fake_run([-2.0], "method=torque_lf", "control.kp=0.1"),
        fake_run([-1.5], "method=evocontrol", "control.kp=0.1"),
        fake_run([-0.5], "method=evocontrol", "control.kp=10"),
    ]
    groups = fake_groups(runs)
    tables = build_tables(groups, per_kp=False)
    assert [t["kp"] for t in tables] == [0.1, 10.0]
    for t in tables:
        methods = [g.method for g in t["groups"]]
        assert methods == ["pd_position", "random", "torque_lf", "evocontrol"]
        assert t["ref"]["best_baseline"]["mean_return"] == -1.0  # PD Position at Kp = 10, as in Table 5
    per_kp = build_tables(groups, per_kp=True)
    assert per_kp[0]["ref"]["best_baseline"]["method"] == "torque_lf"


def fake_trace(law, seed=0, steps=96):
    rng = np.random.default_rng(seed)
    q = np.cumsum(rng.normal(0, 0.02, steps))
    return {"seed": 1, "law": law, "dt": 0.002, "goal": 0.5, "pos_low": [-np.pi], "pos_high": [np.pi],
            "q": q[:, None].tolist(), "target": np.repeat(rng.uniform(-1, 1, steps // 16), 16)[:, None].tolist(),
            "u": rng.uniform(-1, 1, (steps, 1)).tolist(), "reward": (-(q - 0.5) ** 2).tolist(),
            "high_level_action": rng.uniform(-1, 1, (steps // 16, 1)).tolist()}


def test_render_several_kp_and_environments(tmp_path):
    runs = [
        fake_run([-4.0, -3.0], "method=random"),
        fake_run([-1.0, -1.5], "method=pd_position", "control.kp=10"),
        fake_run([-3.0, -2.0], "method=pd_position", "control.kp=0.1"),
        fake_run([-2.0, -2.5], "method=torque_hf", "control.kp=0.1"),
        fake_run([-1.5, -1.0], "method=evocontrol", "control.kp=0.1", "variant=learned_gains"),
        fake_run([-9.0, -8.0], "env=safety_reacher", "method=pd_velocity"),
    ]
    laws = {"random": "torque", "pd_position": "position", "torque_hf": "torque", "evocontrol": "position",
            "pd_velocity": "velocity"}
    for i, r in enumerate(runs):
        r.trace = fake_trace(laws[r.cfg.method], seed=i)
    out = rep.render_report(runs, tmp_path / "out")
    md = (out / "report.md").read_text()
    assert "## Reacher 1D (`reacher1d`), K_p = 0.1" in md and "## Reacher 1D (`reacher1d`), K_p = 10" in md
    assert "## Safety Critical Reacher (`safety_reacher`), K_p = 1 — raw mean returns (not normalised)" in md
    assert md.count("| Direct Torque Cont. - High Freq. (500Hz) |") == 2  # in both Kp tables, as in Table 5
    assert "best non-EvoControl baseline, Fixed Cont. - PD Position, K_p = 10" in md
    names = {p.name for p in (out / "plots").glob("*.png")}
    assert {"learning_curves_reacher1d_kp0.1.png", "learning_curves_reacher1d_kp10.png",
            "state_visitation_reacher1d_kp10.png", "learning_curves_safety_reacher.png",
            "trajectory_reacher1d_torque_hf.png", "trajectory_reacher1d_random.png",
            "trajectory_reacher1d_kp0.1_evocontrol_learned_gains.png", "trajectory_reacher1d_kp10_pd_position.png",
            "trajectory_reacher1d_kp0.1_pd_position.png", "trajectory_safety_reacher_kp1_pd_velocity.png"} <= names
    data = json.loads((out / "report.json").read_text())
    assert [(t["env"], t["kp"]) for t in data["tables"]] == [("reacher1d", 0.1), ("reacher1d", 10.0),
                                                               ("safety_reacher", 1.0)]
    kp01 = rows_by_label(data["tables"][0])
    assert kp01["Fixed Cont. - PD Position"]["R"] == pytest.approx(100 * (-2.5 + 3.5) / (-1.25 + 3.5))
    assert kp01["Fixed Cont. - Random"]["kp"] is None


def test_without_random_or_baseline_the_table_is_raw():
    runs = [fake_run([-2.0, -1.0], "method=pd_position"), fake_run([-1.0, -1.0], "method=evocontrol")]
    (t,) = build_tables(fake_groups(runs), per_kp=False)
    assert not t["ref"]["normalized"] and t["ref"]["reason"] == "no `random` run"
    rows = [group_row(g, t["ref"]) for g in t["groups"]]
    assert all(r["R"] is None for r in rows)
    md = table_markdown(t, rows, per_kp=False)
    assert "raw mean returns (not normalised)" in md.splitlines()[0]
    assert "| R ↑ (n/a: no `random` run) |" in md and "| Fixed Cont. - PD Position | n/a | -1.5 ± " in md


# --- the fixture report -----------------------------------------------------------------------------------------
def test_random_scores_0_and_the_best_baseline_100(report):
    _, data = report
    (table,) = data["tables"]
    assert table["env"] == "reacher1d" and table["normalization"]["normalized"]
    rows = rows_by_label(table)
    assert rows["Fixed Cont. - Random"]["R"] == pytest.approx(0.0, abs=1e-9)
    assert rows["Fixed Cont. - PD Position"]["R"] == pytest.approx(100.0, abs=1e-9)
    assert rows["Fixed Cont. - PD Position"]["seeds"] == 1 and rows["Fixed Cont. - PD Position"]["episodes"] == 8
    assert rows["Fixed Cont. - Random"]["episodes"] == 8
    evo = rows["EvoControl (Full State)"]
    assert np.isfinite(evo["R"]) and evo["R_ci95"] > 0
    ref = table["normalization"]
    assert evo["R"] == pytest.approx(normalized_score(evo["mean_return"], ref["random_return"],
                                                      ref["best_baseline"]["mean_return"]))


def test_report_md_has_the_table_rows_in_paper_order(report):
    out, _ = report
    md = (out / "report.md").read_text()
    assert "## Reacher 1D (`reacher1d`), K_p = 1" in md
    header = "| Same PPO high-level alg. ρ with a low-level policy β of | R ↑ | mean return | seeds | episodes |"
    assert header in md
    rows = [line for line in md.splitlines() if line.startswith("| ") and not line.startswith("| Same")]
    labels = [r.split(" | ")[0].lstrip("| ") for r in rows]
    assert labels == ["Fixed Cont. - PD Position", "Fixed Cont. - Random", "EvoControl (Full State)"]
    assert rows[1].startswith("| Fixed Cont. - Random | 0 ± ")
    assert rows[0].startswith("| Fixed Cont. - PD Position | 100 ± ") and rows[0].endswith("| 1 | 8 |")


def test_plots_exist_and_are_images(report):
    import matplotlib.image as mpimg

    out, data = report
    plots = data["tables"][0]["plots"]
    names = sorted(p.name for p in (out / "plots").glob("*.png"))
    assert names == sorted([
        "learning_curves_reacher1d.png",
        "state_visitation_reacher1d.png",
        "trajectory_reacher1d_kp1_pd_position.png",
        "trajectory_reacher1d_random.png",
        "trajectory_reacher1d_kp1_evocontrol_full_state.png",
        "rho_ablation_reacher1d_kp1_evocontrol_full_state.png",
    ])
    assert plots["learning_curves"] == "plots/learning_curves_reacher1d.png"
    assert set(plots["trajectories"]) == {"Fixed Cont. - PD Position", "Fixed Cont. - Random",
                                          "EvoControl (Full State)"}
    for name in names:
        path = out / "plots" / name
        assert path.stat().st_size > 10_000, name
        img = mpimg.imread(path)
        assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 300
        assert float(np.std(img[..., :3])) > 0.01  # not a blank canvas
    md = (out / "report.md").read_text()
    assert "](plots/learning_curves_reacher1d.png)" in md


def replay_states(html: str) -> dict:
    """The system and frames inside a brax viewer page (the page's base64 zlib'd JSON)."""
    import base64
    import re
    import zlib

    (blob,) = re.findall(r'var system = "([^"]+)"', html)
    return json.loads(zlib.decompress(base64.b64decode(blob)))


def test_rho_ablation_episodes_and_replays(runs, report):
    """The EvoControl run's episode is recorded under the trained, a random and a zero rho (appendix J.10): the
    same episode (its goal), zero actions for the zero rho, fresh U[-1, 1] draws for the random one; every run gets
    a replay linked from the report, holding its episode's frames."""
    out, data = report
    cache = json.loads((runs["evocontrol-full_state-s0"] / "eval.json").read_text())
    tr = {t["rho"]: t for t in cache["traces"].values()}
    assert set(tr) == {"trained", "random", "zero"}
    assert len({t["goal"] for t in tr.values()}) == 1
    zero, rand = np.asarray(tr["zero"]["high_level_action"]), np.asarray(tr["random"]["high_level_action"])
    assert zero.shape == rand.shape == (6, 1) and np.all(zero == 0.0)
    assert np.all(np.abs(rand) <= 1.0) and len(np.unique(rand)) == 6
    assert not np.array_equal(np.asarray(tr["trained"]["high_level_action"]), rand)
    md = (out / "report.md").read_text()
    assert "](plots/rho_ablation_reacher1d_kp1_evocontrol_full_state.png)" in md
    runs_by_method = {r["method"]: r for r in data["runs"]}
    assert runs_by_method["evocontrol"]["replay"] == "replays/replay_reacher1d_kp1_evocontrol_full_state_s0.html"
    for r in data["runs"]:
        assert f"]({r['replay']})" in md
        frames = replay_states((out / r["replay"]).read_text())["states"]["x"]
        assert len(frames) == 12  # 96 low-level steps, a frame every 8


def test_eval_rho_zero_feeds_zero_actions_and_html_replays_that_episode(runs, report, tmp_path, capsys,
                                                                       monkeypatch):
    """`evoctl eval --rho zero`: every high-level step of the evaluation (8 episodes x 6 high-level steps) gets the
    action 0, recorded where the bi-level rollout receives it; the trained rho's return (the report's, read back)
    is printed beside it, and eval.json keeps the two under their own keys. `--html`: brax's viewer page holds the
    episode's frames, one every 8 low-level steps, whose arm angles are the recorded episode's."""
    import weakref

    from evoctl.cli import main
    from evoctl.control.bilevel import BiLevel
    from evoctl.eval import evaluate
    from evoctl.runtime.programs import ProgramCache

    seen = []
    real = BiLevel.high_level_step

    def recording(self, carry, action, beta, record=False, hold=True):
        jax.debug.callback(lambda a: seen.append(np.asarray(a).reshape(-1, 1)), action)
        return real(self, carry, action, beta, record, hold)

    monkeypatch.setattr(BiLevel, "high_level_step", recording)
    monkeypatch.setattr(evaluate, "_PROGRAMS", weakref.WeakKeyDictionary())  # compiled again, with the recorder
    # and traced again: the program cache keys programs by evoctl's sources, which the recorder does not change
    monkeypatch.setattr(ProgramCache, "default", classmethod(lambda cls: None))
    run_dir, page = runs["evocontrol-full_state-s0"], tmp_path / "zero.html"
    assert main(["eval", str(run_dir), "--rho", "zero", "--json", "--html", str(page)]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    actions = np.concatenate(seen)
    assert actions.shape == (8 * 6, 1) and np.all(actions == 0.0)  # (the replayed episode: the report's record)
    assert result["rho"] == "zero" and not result["cached"] and len(result["returns"]) == 8
    cache = json.loads((run_dir / "eval.json").read_text())
    key = f"{result['checkpoint']}|episodes=8|seed={result['eval_seed']}"
    trained = cache["evaluations"][key]
    assert result["trained_rho"] == {"mean_return": trained["mean_return"], "ci95": trained["ci95"]}
    assert cache["evaluations"][key + "|rho=zero"]["returns"] == result["returns"] != trained["returns"]

    trace = cache["traces"][f"{result['checkpoint']}|seed={result['eval_seed']}|rho=zero"]
    system = replay_states(page.read_text())
    frames = system["states"]["x"]
    assert len(frames) == 12 == result["html"]["frames"]  # 96 low-level steps, a frame every 8 at 500 Hz
    assert system["opt"]["timestep"] == pytest.approx(8 * 0.002)  # played at the episode's own speed
    rot = np.asarray([f["rot"][system["link_names"].index("body0")] for f in frames])  # (w, x, y, z) about z
    angle = 2 * np.arctan2(rot[:, 3], rot[:, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * (angle - np.asarray(trace["q"])[::8, 0]))), 0, atol=1e-5)


def test_learning_curve_counts_rho_steps(runs):
    for name in ("pd_position-s0", "evocontrol-full_state-s0"):
        cfg = tiny(*FIXTURE_RUNS[name])
        xs, ys = learning_curve(runs[name], cfg)
        per_update = cfg.ppo.num_envs * cfg.ppo.num_steps
        # one point per PPO update (256 rho steps each); ES generations move no rho step
        np.testing.assert_array_equal(xs, per_update * np.arange(1, cfg.ppo.total_steps // per_update + 1))
        assert np.all(np.isfinite(ys)) and np.all(ys < 0)  # reacher rewards are negative


def test_mean_curve_over_seeds():
    a = (np.array([256, 512, 768]), np.array([-3.0, -2.0, -1.0]))
    b = (np.array([256, 512]), np.array([-5.0, -4.0]))
    xs, mean, lo, hi = mean_curve([a, b])
    np.testing.assert_array_equal(xs, [256, 512, 768])
    np.testing.assert_allclose(mean, [-4.0, -3.0, -1.0])
    np.testing.assert_allclose(lo, [-5.0, -4.0, -1.0])
    np.testing.assert_allclose(hi, [-3.0, -2.0, -1.0])


def test_eval_cache_reused_without_reevaluating(runs, report, tmp_path, monkeypatch):
    import evoctl.eval.evaluate as ev
    import evoctl.eval.cache as eval_cache

    _, first = report
    for d in runs.values():
        cache = json.loads((d / "eval.json").read_text())
        (key,) = [k for k in cache["evaluations"] if "|rho=" not in k]  # (`evoctl eval --rho` adds its own)
        ckpt = cache["evaluations"][key]["checkpoint"]
        assert key == f"{ckpt}|episodes=8|seed=1000003" and ckpt.startswith("ckpt-")
        assert len(cache["evaluations"][key]["returns"]) == 8
        rhos = ["", "|rho=random", "|rho=zero"] if "evocontrol" in d.name else [""]  # J.10's, for EvoControl
        assert sorted(cache["traces"]) == [f"{ckpt}|seed=1000003{rho}" for rho in rhos]

    def boom(*a, **k):
        raise AssertionError("re-evaluated although eval.json had the result")

    monkeypatch.setattr(ev, "evaluate_returns", boom)
    monkeypatch.setattr(ev, "trace", boom)
    monkeypatch.setattr(eval_cache, "open_run", boom)
    out = rep.write_report(list(runs.values()) + [runs["random-s0"]], tmp_path / "again", plots=False)
    again = json.loads((out / "report.json").read_text())
    assert all(r["cached"] for r in again["runs"]) and len(again["runs"]) == len(runs)
    assert again["tables"][0]["rows"] == first["tables"][0]["rows"]


def test_raw_report_when_the_environment_has_no_random_run(runs, tmp_path):
    out = rep.write_report([runs["pd_position-s0"], runs["evocontrol-full_state-s0"]], tmp_path / "raw")
    md = (out / "report.md").read_text()
    assert "— raw mean returns (not normalised)" in md and "no `random` run" in md
    data = json.loads((out / "report.json").read_text())
    assert all(r["R"] is None for r in data["tables"][0]["rows"])


def test_missing_or_empty_run_dirs(tmp_path):
    from evoctl.rundir import RunDirError

    with pytest.raises(RunDirError, match="no such run directory"):
        rep.write_report([tmp_path / "nope"], tmp_path / "out")
    assert not (tmp_path / "nope").exists()
