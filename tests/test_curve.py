"""The learning curve a run records while it trains (`eval.every`, Figures 3-12): recorded at the schedule's points,
the training the same bits with and without it, a resumed run's curve without a duplicate or a gap, and the report's
figure drawn from it (mean over seeds, the pooled episodes' std shaded)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from bits import assert_same_bits
from tb_events import tb_scalars

from evoctl.config import load_config, result_free, with_settings
from evoctl.eval import plots
from evoctl.eval.cache import RunEval
from evoctl.eval.tables import Group, build_tables, group_key
from evoctl.io.metrics import CURVE_KIND, MetricsLogger, read_curve, read_metrics
from evoctl.learn.evocontrol import evaluation_keys
from evoctl.runtime.units import units_for
from evoctl.training import Run, run_to_end

TINY = "configs/tiny.yaml"
CURVE = ["eval.every=3", "eval.curve_episodes=2"]
# tiny.yaml: 4 sections of 2 PPO updates (256 rho steps each) then 2 generations, 4 units a section; section 0's
# generations are skipped (alpha = 1). Points: the start (unit 0), updates 3 and 6 (units 5 and 10), the last update
# (unit 14), the ends of the sections that evolved beta_NN (units 8, 12) and the end (16).
STEPS = [0, 5, 8, 10, 12, 14, 16]
RHO = [0, 768, 1024, 1536, 1536, 2048, 2048]


class Kill(Exception):
    pass


@pytest.fixture(scope="module")
def curved(tmp_path_factory):
    run = Run.create(tmp_path_factory.mktemp("curve") / "run", load_config(TINY, CURVE))
    return run, run.train()


def test_the_curve_is_recorded_at_its_points(curved):
    run, final = curved
    c = read_curve(run.dir)
    assert c["step"].tolist() == STEPS and c["rho_steps"].tolist() == RHO
    assert c["episodes"].tolist() == [2.0] * len(STEPS)
    assert c["env_steps"][-1] == run.ec.schedule.env_steps_total and np.all(np.diff(c["env_steps"]) > 0)
    # The first and the last point are the evaluation of the initial and the final state on eval.seed's episodes.
    keys = evaluation_keys(run.cfg.eval.seed, 2)
    for i, state in ((0, run.units.init()), (-1, final)):
        returns = np.asarray(run.units.curve_returns(state, keys), np.float64)
        assert c["return_mean"][i] == np.mean(returns) and c["return_std"][i] == np.std(returns, ddof=1)
    assert len(set(c["return_mean"].tolist())) > 1  # the policy changes along the curve
    shown = tb_scalars(run.dir / "tb")
    assert sorted(s for tag, s in shown if tag == f"{CURVE_KIND}/return_mean") == STEPS


def test_the_training_is_the_same_bits_with_and_without_the_curve(curved):
    _, final = curved
    without = load_config(TINY)
    assert without.eval.every == 0  # tiny.yaml has it off
    assert_same_bits(run_to_end(units_for(without)), final)
    assert result_free("eval.every") and result_free("eval.curve_episodes") and not result_free("eval.episodes")
    assert with_settings(without, CURVE).eval.every == 3  # a run may continue with a curve turned on


@pytest.mark.parametrize("kill_after", [5, 10])
def test_a_resumed_run_continues_its_curve_without_duplicates(curved, tmp_path, kill_after):
    """Killed after unit 5 (its point dispatched, not read; resumed from unit 4) and after the section end of unit
    8 (its point dispatched and its state checkpointed: the resumed run evaluates the state it starts from)."""
    reference, _ = curved
    run = Run.create(tmp_path / "run", load_config(TINY, CURVE))
    count = {"n": 0}

    def progress(info):
        count["n"] += 1
        if count["n"] == kill_after:
            raise Kill

    with pytest.raises(Kill):
        run.train(progress=progress)
    before = read_curve(run.dir)["step"].tolist()
    assert before and before[-1] < STEPS[-1]
    resumed, state, _ = Run.open(run.dir)
    resumed.train(state)
    steps = [r["step"] for r in read_metrics(run.dir, CURVE_KIND, "return_mean")]
    assert sorted(steps) == STEPS  # each point once
    got, want = read_curve(run.dir), read_curve(reference.dir)
    for name in ("rho_steps", "env_steps", "return_mean", "return_std"):
        assert np.array_equal(got[name], want[name]), name
    shown = tb_scalars(run.dir / "tb")
    assert all(len(shown[(f"{CURVE_KIND}/return_mean", s)]) == 1 for s in STEPS)


# --- the report's figure, from hand-made curves ---------------------------------------------------------------------
def _write_curve(run_dir: Path, rho: list[int], returns: np.ndarray) -> None:
    """A run's metrics holding the curve points `returns` (points, episodes) at `rho` (one PPO update = 256)."""
    with MetricsLogger(run_dir, tensorboard=False) as m:
        for i, (x, r) in enumerate(zip(rho, returns)):
            m.log(CURVE_KIND, i, {"rho_steps": x, "env_steps": 16 * x, "return_mean": r.mean(),
                                  "return_std": r.std(ddof=1), "episodes": r.size, "alpha": 1.0, "section": 0})


def test_the_report_draws_evaluation_return_against_rho_steps(tmp_path, monkeypatch):
    rng = np.random.default_rng(0)
    rho = [0, 512, 1024]
    made = {}
    evals = []
    for overrides in (["method=pd_position"], ["method=pd_position", "seed=1"], ["method=evocontrol"],
                      ["method=random"]):
        cfg = load_config(TINY, overrides)
        d = tmp_path / "-".join(overrides)
        returns = rng.normal(size=(len(rho), 4)) + np.arange(len(rho))[:, None]
        if cfg.method != "random":
            _write_curve(d, rho, returns)
        made[tuple(overrides)] = returns
        evals.append(RunEval(d, cfg, "ckpt-00000001.parquet", 4, cfg.eval.seed, returns[-1], {"phase": "done"}, None,
                             True))
    groups = {}
    for e in evals:
        groups.setdefault(group_key(e.cfg), Group(*group_key(e.cfg))).runs.append(e)
    (table,) = build_tables(groups, per_kp=False)
    drawn, real_save = {}, plots._save

    def save(fig, path):
        drawn["fig"] = fig
        return real_save(fig, path)

    monkeypatch.setattr(plots, "_save", save)
    path = plots.plot_learning_curves(table, tmp_path / "plots" / "learning_curves_reacher1d.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (ax,) = drawn["fig"].axes
    assert "evaluation return" in ax.get_ylabel() and "ρ policy steps" in ax.get_xlabel()
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    pd = lines["Fixed Cont. - PD Position (2 seeds)"]
    both = np.concatenate([made[("method=pd_position",)], made[("method=pd_position", "seed=1")]], axis=1)
    assert pd.get_xdata().tolist() == rho
    np.testing.assert_allclose(pd.get_ydata(), both.mean(axis=1), rtol=1e-12)  # mean over seeds
    xs, mean, std = plots.pooled_curve([read_curve(e.run_dir) for e in evals[:2]])
    np.testing.assert_allclose(std, both.std(axis=1, ddof=1), rtol=1e-12)  # every seed's episodes pooled
    assert any(label.startswith("EvoControl") for label in lines)
    assert any("Random" in label for label in lines)  # the random baseline: its evaluation return, a line
