"""Appendix J's ablations as reproduce.py cells: the plan `--dry-run` lists (J.3's budgets and es_pop_size sweep,
J.8's A/B sizes, J.10's evaluations of the Table 3 runs, cells already measured skipped) and the tables
`evoctl.eval.results` builds from their rows beside the paper's R ("not run" where a cell is missing)."""

from __future__ import annotations

import json
import re
import runpy
from pathlib import Path

import pytest

from evoctl.eval import paper
from evoctl.eval.results import NOT_RUN, CellKey, ResultsError, ablation_markdown, build_ablation, build_cells

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def reproduce():
    return runpy.run_path(str(ROOT / "benchmarks" / "reproduce.py"), run_name="reproduce")["main"]


def dry_run(reproduce, capsys, tmp_path, *args) -> dict[str, str]:
    assert reproduce(["--dry-run", "--out", str(tmp_path), "--seeds", "0", *args]) == 0
    out = capsys.readouterr().out
    cells = dict(re.findall(r"^would run: (\S+) seeds \[0\]  \((.*)\)$", out, re.M))
    cells["_skipped"] = " ".join(re.findall(r"^skip \(measured\): (\S+)$", out, re.M))
    return cells


def test_dry_run_lists_the_ablation_cells_with_their_overrides(reproduce, capsys, tmp_path):
    (tmp_path / "reproduce-paper-cpu.jsonl").write_text(json.dumps({"name": "j1-reacher1d-evocontrol-target-s0"}) + "\n")
    cells = dry_run(reproduce, capsys, tmp_path, "--budget", "paper", "--table", "ablations", "--pop-sizes", "16", "64",
                    "--envs", "reacher1d", "ant")
    # the Table 3 cells every ablation is scored against come first, on each env J.1 / J.3.1 runs
    assert list(cells)[:2] == ["t3-reacher1d-random", "t3-reacher1d-pd_position"]
    assert cells["t3-ant-random"] == "env=ant method=random"
    assert cells["j1-ant-evocontrol-full_state"] == "env=ant method=evocontrol variant=full_state low_level=ppo"
    assert "j1-reacher1d-evocontrol-target" not in cells and cells["_skipped"] == "j1-reacher1d-evocontrol-target-s0"
    assert "j1-reacher1d-evocontrol-learned_gains" not in cells  # Table 8 has no Learned Gains row
    # J.3.1: a baseline gets EvoControl's low-level steps at budget_pop_size P; EvoControl runs at P, rollouts 1
    assert cells["j3-1-reacher1d-pop16-pd_position"] == ("env=reacher1d method=pd_position budget=low_level_steps "
                                                         "budget_pop_size=16")
    assert cells["j3-1-ant-pop64-evocontrol-target"].endswith("variant=target es.pop_size=64 es.rollouts=1")
    # J.3.2: the sequential steps, EvoControl with the default rollouts; Reacher 1D only
    assert cells["j3-2-reacher1d-pop64-torque_hf"].endswith("budget=sequential_steps budget_pop_size=64")
    assert cells["j3-2-reacher1d-pop16-evocontrol-full_state"].endswith("variant=full_state es.pop_size=16")
    assert not any(c.startswith("j3-2-ant") or "pop32" in c or c.startswith("j8a-ant") for c in cells)
    assert not any(c.startswith("j3") and c.endswith("-random") for c in cells)  # Table 3's Random serves
    # J.8: A and B at the paper's sizes (Tables 26-27)
    assert cells["j8a-reacher1d-pd_position"].endswith("rho_es.generations=8 rho_es.pop_size=256 rho_es.rollouts=1")
    assert cells["j8b-reacher1d-evocontrol-target"].endswith("rho_es.generations=8 rho_es.pop_size=512 "
                                                             "rho_es.rollouts=16")
    assert "high_level=pgpe" in cells["j8b-reacher1d-evocontrol-target"]
    # J.10: no training, the Table 3 EvoControl runs evaluated with rho replaced
    assert cells["j10-reacher1d-rho_zero-evocontrol-target"] == "evaluate t3-reacher1d-evocontrol-target with rho zero"
    assert len([c for c in cells if c.startswith("j10")]) == 4
    # the default sweep is the paper's, and the reduced budget's J.8 A keeps rho's steps near ppo.total_steps
    cells = dry_run(reproduce, capsys, tmp_path, "--budget", "reduced", "--table", "j3", "j8", "--only", "pd_position")
    assert [c for c in cells if c.startswith("j3-1")] == [f"j3-1-reacher1d-pop{p}-pd_position"
                                                           for p in paper.J3_POP_SIZES]
    assert "rho_es.pop_size=96 rho_es.rollouts=1" in cells["j8a-reacher1d-pd_position"]
    assert not any(c.startswith(("j1", "j10")) for c in cells)
    # a cell's name where a row's is wanted matches nothing: refused, naming the rows, rather than running nothing
    with pytest.raises(SystemExit) as refused:
        reproduce(["--dry-run", "--out", str(tmp_path), "--only", "t3-ant-random"])
    assert refused.value.code == 2 and "choose from 'evocontrol-full_state'" in capsys.readouterr().err


def row(name, method, returns, env="reacher1d", variant=None, **extra):
    r = {"env": env, "method": method, "variant": variant, "seed": 0, "returns": returns, "alpha": 0.125,
         "name": f"{name}-s0", "budget": "paper", "device": "cpu", "train_wall_s": 5.0, "seeds_together": 1}
    return r | extra


ROWS = [
    row("t3-reacher1d-random", "random", [-4.0, -4.0]),
    row("t3-reacher1d-pd_position", "pd_position", [-2.0, -2.0]),  # Table 3's best baseline: R 100
    row("t3-reacher1d-evocontrol-full_state", "evocontrol", [-1.0, -1.0], variant="full_state"),
    row("j1-reacher1d-evocontrol-full_state", "evocontrol", [0.0, 0.0], variant="full_state", low_level="ppo",
        alpha_zero={"mean_return": -3.0, "returns": [-3.0, -3.0], "alpha": 0.0}),
    row("j3-1-reacher1d-pop16-pd_position", "pd_position", [-1.0, -1.0]),  # J.3.1's best at pop 16: its own 100
    row("j3-1-reacher1d-pop16-evocontrol-full_state", "evocontrol", [-2.5, -2.5], variant="full_state"),
    row("j10-reacher1d-rho_zero-evocontrol-full_state", "evocontrol", [-3.0, -3.0], variant="full_state", rho="zero"),
]


def lines(sections, title_start):
    (s,) = [s for s in sections if s.title.startswith(title_start)]
    return s, {ln.label: ln for ln in s.lines}


def test_ablation_tables_put_each_row_in_its_cell_beside_the_paper():
    cells = build_cells(ROWS)
    s, j1 = lines(build_ablation("j1", "paper", cells), "Reacher 1D")
    assert s.ref.random_return == -4.0 and s.ref.best == CellKey("3", "reacher1d", "pd_position")
    ppo = j1["EvoControl (Full State), β_NN by PPO"]
    assert s.ref.score(ppo.stats.mean) == 200.0 and ppo.paper_r == "80.1±31.5"  # Table 8's Reacher 1D column
    assert s.ref.score(j1["EvoControl (Full State), β_NN by PGPE (Table 3 cell)"].stats.mean) == 150.0
    assert j1["EvoControl (Target), β_NN by PPO"].cell is None
    # Algorithm 2's last alpha = 0, where the row has it, on the same scale; the paper prints none
    at_zero = j1["EvoControl (Full State), β_NN by PPO, α = 0"]
    assert s.ref.score(at_zero.stats.mean) == 50.0 and at_zero.paper_r is None
    assert "EvoControl (Full State), β_NN by PGPE (Table 3 cell), α = 0" not in j1  # that row has no alpha_zero
    # J.3.1: R per es_pop_size column, on that column's retrained baselines; Table 3's Random is every column's 0
    sections = build_ablation("j3-1", "paper", cells)
    assert [s.title for s in sections][:2] == ["Reacher 1D, es_pop_size = 16 (Table 10)",
                                               "Reacher 1D, es_pop_size = 32 (Table 11)"]
    s16, pop16 = lines(sections, "Reacher 1D, es_pop_size = 16")
    assert s16.ref.best_return == -1.0 and s16.ref.score(pop16["EvoControl (Full State)"].stats.mean) == 50.0
    assert pop16["Fixed Cont. - PD Position"].paper_r == paper.TABLE10_14_R[16]["pd_position"][2] == "86±0.672"
    s32, pop32 = lines(sections, "Reacher 1D, es_pop_size = 32")
    assert pop32["Fixed Cont. - PD Position"].cell is None and not s32.ref.normalized
    # J.10: the zero-rho evaluation on Table 3's scale; the paper prints no value
    s, j10 = lines(build_ablation("j10", "paper", cells), "Reacher 1D")
    zero = j10["EvoControl (Full State), zero ρ (a_k = 0)"]
    assert s.ref.score(zero.stats.mean) == 50.0 and zero.paper_r is None
    assert j10["EvoControl (Target), random ρ (a_k ~ U[-1, 1])"].cell is None
    # the Markdown: measured values, "not run" elsewhere, the paper's R beside each row
    md = ablation_markdown("j3-1", "paper", cells)
    summary_pd = next(ln for ln in md.splitlines() if ln.startswith("| Fixed Cont. - PD Position |"))
    assert summary_pd.startswith("| Fixed Cont. - PD Position | 100 ± 0 | not run | not run |")
    assert "| ↳ paper | 86 ± 0.672 | 86.3 ± 0.645 | 88.7 ± 2.6 | 86 ± 2.76 | 85.4 ± 2.66 |" in md
    md = ablation_markdown("j8", "paper", cells)
    assert f"| Fixed Cont. - PD Position, ρ by PGPE, 1M ρ steps (A) | {NOT_RUN} |" in md and "136 ± 1.02" not in md
    assert "| 86.7 ± 0.179 |" in md  # Table 26's A row, Reacher 1D column


def test_ablation_rows_that_disagree_with_their_name_are_refused():
    with pytest.raises(ResultsError, match="without its popP"):
        build_cells([row("j3-1-reacher1d-pd_position", "pd_position", [1.0])])
    with pytest.raises(ResultsError, match="rho 'random'"):
        build_cells([row("j10-reacher1d-rho_zero-evocontrol-target", "evocontrol", [1.0], variant="target",
                         rho="random")])
    with pytest.raises(ResultsError, match="J.1 trains"):
        build_cells([row("j1-reacher1d-pd_position", "pd_position", [1.0])])


def test_cells_at_once_each_get_a_command_that_finds_their_cell(reproduce, capsys, tmp_path):
    """`--jobs N` runs each cell as `reproduce.py --cell NAME` (found among the same tables, envs and rows) and
    records N beside its wall time."""
    ns = runpy.run_path(str(ROOT / "benchmarks" / "reproduce.py"), run_name="reproduce")
    args = ns["argparse"].Namespace(budget="paper", table=["3"], seeds=[0, 1], out=str(tmp_path), jobs=3,
                                    envs=["ant"], only=["random"], kp=None, pop_sizes=None, runs_dir=None)
    cmd = ns["cell_command"](args, "t3-ant-random")
    assert cmd[cmd.index("--cell") + 1] == "t3-ant-random" and cmd[cmd.index("--cells-at-once") + 1] == "3"
    assert cmd[cmd.index("--envs"):cmd.index("--envs") + 4] == ["--envs", "ant", "--only", "random"]
    assert dry_run(reproduce, capsys, tmp_path, *cmd[cmd.index("--budget"):cmd.index("--seeds")],
                   "--cell", "t3-ant-random", "--envs", "ant") == {"t3-ant-random": "env=ant method=random",
                                                                   "_skipped": ""}


def test_cells_at_once_run_n_at_a_time_and_a_failed_cell_is_named(tmp_path, capsys):
    """`run_at_once` keeps `--jobs` cell processes going until every missing cell ran (the cell processes stand in
    here: each notes when it started and ended), skips measured cells, and stops naming the cells that failed."""
    ns = runpy.run_path(str(ROOT / "benchmarks" / "reproduce.py"), run_name="reproduce")
    log = tmp_path / "spans"
    child = ("import sys, time; t = time.time(); time.sleep(0.4); "
             f"open({str(log)!r}, 'a').write(f'{{sys.argv[1]}} {{t}} {{time.time()}}\\n'); "
             "sys.exit(3 if sys.argv[1] == 'c3' else 0)")
    # (run_path's namespace is a copy of the script's globals: the function's own are patched)
    ns["run_at_once"].__globals__["cell_command"] = lambda args, cell: [ns["sys"].executable, "-c", child, cell]
    args = ns["argparse"].Namespace(jobs=2, seeds=[0], time_limit=None)
    cells = [(f"c{i}", []) for i in range(5)]
    with pytest.raises(SystemExit, match="cells that failed: c3$"):
        ns["run_at_once"](cells, args, {"c1-s0": "measured"}, start=0.0)
    spans = {name: (float(a), float(b)) for name, a, b in (ln.split() for ln in log.read_text().splitlines())}
    assert sorted(spans) == ["c0", "c2", "c3", "c4"]  # c1 was measured
    at_once = max(sum(a <= t < b for a, b in spans.values()) for t, _ in spans.values())
    assert at_once == 2
