"""Tables 3-5 from reproduce.py's jsonl (`evoctl.eval.results`, `benchmarks/tables.py`): pooling over seeds and
devices, the normalised score against hand-computed values, "not run" cells, the across-seed bootstrap, Table 5's
Kd rules and Kp-free rows, the README's generated blocks, and the learning-curve figures."""

from __future__ import annotations

import json
import math
import runpy
from pathlib import Path

import numpy as np
import pytest

from evoctl.eval import paper
from evoctl.eval.plots import pooled_curve
from evoctl.eval.results import (
    NOT_RUN,
    CellKey,
    ResultsError,
    build_cells,
    build_table,
    fill_blocks,
    read_rows,
    render_blocks,
    render_document,
    section_curves,
)
from evoctl.eval.stats import Z95, seed_bootstrap_ci

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def row(name, method, seed, returns, env="hopper", variant=None, device="cpu", **extra):
    r = {"env": env, "method": method, "variant": variant, "seed": seed, "kp": 1.0, "episodes": len(returns),
         "mean_return": float(np.mean(returns)), "returns": [float(x) for x in returns], "alpha": 1.0,
         "name": f"{name}-s{seed}", "budget": "paper", "device": device, "train_wall_s": 10.0 + seed,
         "seeds_together": 1}
    r.update(extra)
    return r


# 3 methods x 2 seeds x 4 episodes on Table 3's Hopper; PD Position's seed 1 ran on another device.
FIXTURE = [
    row("t3-hopper-random", "random", 0, [-4, -4, -2, -2]),
    row("t3-hopper-random", "random", 1, [-3, -3, -3, -3]),  # pooled mean -3
    row("t3-hopper-pd_position", "pd_position", 0, [-1, -1, -1, -1]),
    row("t3-hopper-pd_position", "pd_position", 1, [-2, -2, 0, 0], device="NVIDIA_H200",
        cells_at_once=4),  # pooled mean -1; trained beside 3 other cells (reproduce.py --jobs 4)
    row("t3-hopper-evocontrol-full_state", "evocontrol", 0, [0, 0, 1, 1], variant="full_state", alpha=0.125,
        alpha_zero={"mean_return": -1.0, "returns": [-2, -1, -1, 0], "alpha": 0.0}),
    row("t3-hopper-evocontrol-full_state", "evocontrol", 1, [1, 1, 1, 1], variant="full_state", alpha=0.125,
        alpha_zero={"mean_return": -1.0, "returns": [-1, -1, -1, -1], "alpha": 0.0}),  # pooled 0.75; at α = 0: -1
]


@pytest.fixture()
def jsonl(tmp_path):
    path = tmp_path / "reproduce-paper-cpu.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in FIXTURE))
    return path


def lines_of(table, env):
    (section,) = [s for s in table.sections if s.env == env]
    return {ln.label: ln for ln in section.lines}


def test_pooled_means_and_the_normalised_score(jsonl):
    t = build_table("3", "paper", build_cells(read_rows([jsonl])))
    ref = t.refs["hopper"]
    assert ref.random_return == -3.0 and ref.best_return == -1.0 and ref.best.row == "pd_position"
    lines = lines_of(t, "hopper")
    pd = lines["Fixed Cont. - PD Position"].stats
    assert (pd.mean, pd.seeds, pd.runs, pd.episodes) == (-1.0, 2, 2, 8)
    assert set(pd.wall) == {"cpu", "NVIDIA_H200"}  # pooled whatever the device, each device's time kept
    assert pd.wall["NVIDIA_H200"] == (11.0, 1, 4) and pd.wall["cpu"] == (10.0, 1, 1)
    # R = 100 (J - J_random) / (J_best - J_random), span 2: PD 100, EvoControl 100 * 3.75 / 2, Random 0
    evo = lines["EvoControl (Full State)"].stats
    zero = lines["EvoControl (Full State), α = 0"].stats
    assert evo.mean == 0.75 and zero.mean == -1.0
    assert [ref.score(s.mean) for s in (pd, evo, zero)] == [100.0, 187.5, 100.0]
    assert ref.score(lines["Fixed Cont. - Random"].stats.mean) == 0.0
    # the paper's CI over the 8 pooled episodes, in R units: PD's returns have mean -1 and variance 4/7
    assert pd.ci95 == pytest.approx(Z95 * math.sqrt(4 / 7) / math.sqrt(8))
    assert ref.scale(pd.ci95) == pytest.approx(50 * Z95 * math.sqrt(4 / 7) / math.sqrt(8))


def test_not_run_cells_and_the_paper_values(jsonl):
    md = render_blocks(read_rows([jsonl]))["paper-table3"]
    table = [ln for ln in md.splitlines() if ln.startswith("| ")]
    pd_int = next(ln for ln in table if ln.startswith("| Fixed Cont. - PD Int. Velocity |"))
    assert pd_int.count(NOT_RUN) == len(paper.TABLE3_ENVS)  # no data in any env, Hopper included
    pd = next(ln for ln in table if ln.startswith("| Fixed Cont. - PD Position |")).split(" | ")
    hopper = 1 + paper.TABLE3_ENVS.index("hopper")
    assert pd[hopper].startswith("100 ± 26.2") and pd[hopper - 1] == NOT_RUN
    paper_row = table[table.index(next(ln for ln in table if ln.startswith("| Fixed Cont. - PD Position |"))) + 1]
    assert paper_row.startswith("| ↳ paper | 100 ± 6.56 | 61.2 ± 0.441 | 91.6 ± 1.23 |")
    evo = next(ln for ln in table if ln.startswith("| EvoControl (Full State) |")).split(" | ")
    assert evo[hopper].startswith("188 ± ")
    # the Hopper detail: seeds, episodes, devices; the across-seed CI; Table 24's and 25's values beside ours
    detail = next(ln for ln in table if ln.startswith("| Fixed Cont. - PD Position |") and "(CPU)" in ln)
    assert "| 2 | 8 |" in detail and "11 s (H200, 4 runs at once); 10 s (CPU)" in detail and "1.05e+03 ± 12.7" in detail
    assert "devices: NVIDIA H200, CPU" in md
    assert "Not run at all: Ant, HalfCheetah," in md


def test_a_run_continued_on_another_device_reports_its_wall_time_as_both(tmp_path):
    """reproduce.py's `attempts`: a cell begun on an H200 beside 3 other cells and finished on an H100 alone."""
    attempts = [{"device": "NVIDIA_H200", "cells_at_once": 4, "from_s": 0.0},
                {"device": "NVIDIA_H100_80GB_HBM3", "cells_at_once": 1, "from_s": 300.0}]
    path = tmp_path / "reproduce-paper-NVIDIA_H100_80GB_HBM3.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in (
        row("t3-hopper-random", "random", 0, [-3, -3, -3, -3]),
        row("t3-hopper-pd_position", "pd_position", 0, [-1, -1, -1, -1], device="NVIDIA_H100_80GB_HBM3",
            cells_at_once=4, attempts=attempts))))
    pd = lines_of(build_table("3", "paper", build_cells(read_rows([path]))), "hopper")["Fixed Cont. - PD Position"]
    assert pd.stats.wall == {"NVIDIA_H100_80GB_HBM3 + NVIDIA_H200": (10.0, 1, 4)}
    detail = render_blocks(read_rows([path]))["paper-table3"]
    assert "10 s (H100 + H200, 4 runs at once)" in detail


def test_the_bootstrap_is_deterministic_brackets_the_mean_and_resamples_seeds(jsonl):
    t = build_table("3", "paper", build_cells(read_rows([jsonl])))
    for ln in lines_of(t, "hopper").values():
        if ln.stats is None:
            continue
        lo, hi = ln.stats.seed_ci
        assert lo <= ln.stats.mean <= hi
        evaluation = [x for _, x in ln.cell.evaluation(ln.zero)]
        assert seed_bootstrap_ci(evaluation) == seed_bootstrap_ci(evaluation) == (lo, hi)
    # seeds constant within, 0 and 1 apart: resampled means are 0, 0.5 or 1 (1/4, 1/2, 1/4), an interval of [0, 1]
    # where resampling the 8 episodes alone would stay near 0.5
    assert seed_bootstrap_ci([[0.0] * 4, [1.0] * 4]) == (0.0, 1.0)
    assert seed_bootstrap_ci([[-1.0] * 4, [-1.0] * 3]) == (-1.0, -1.0)
    with pytest.raises(ValueError):
        seed_bootstrap_ci([[1.0, 2.0]])


def test_seeds_with_the_same_returns_count_as_one_evaluation():
    """Random trains nothing and every seed is evaluated on eval.seed's episodes: three seeds, one set of returns.
    Pooled, the copies would make 4 episodes 12 and narrow the CI by sqrt(3); they count once."""
    once = [-4.0, -2.0, -3.0, -3.0]
    rows = [row("t3-hopper-random", "random", s, once) for s in range(3)] + [
        row("t3-hopper-pd_position", "pd_position", s, [-1.0, -2.0, 0.0, -1.0 + s]) for s in range(2)]
    lines = lines_of(build_table("3", "paper", build_cells(rows)), "hopper")
    rand = lines["Fixed Cont. - Random"].stats
    assert (rand.seeds, rand.runs, rand.evaluations, rand.episodes) == (3, 3, 1, 4)
    assert rand.mean == -3.0 and rand.ci95 == pytest.approx(Z95 * np.std(once, ddof=1) / 2)
    assert rand.seed_ci is None
    pd = lines["Fixed Cont. - PD Position"].stats  # two different evaluations: both pooled, both resampled
    assert (pd.evaluations, pd.episodes) == (2, 8) and pd.seed_ci is not None
    detail = next(ln for ln in render_blocks(rows)["paper-table3"].splitlines()
                  if ln.startswith("| Fixed Cont. - Random |") and "(CPU)" in ln)
    assert "— (1 evaluation: the seeds' returns are the same) | 3 | 4 |" in detail


def test_table5_kd_rules_and_kp_free_rows():
    rows = [
        row("t5-reacher1d-kp1-random", "random", 0, [-4.0], env="reacher1d"),
        row("t5-reacher1d-kp1-torque_lf", "torque_lf", 0, [-2.0], env="reacher1d"),
        row("t5-reacher1d-kp1-kdtuned-torque_lf", "torque_lf", 1, [-2.0], env="reacher1d"),  # the same cell
        row("t5-reacher1d-kp10-kdtuned-pd_position", "pd_position", 0, [-1.0], env="reacher1d"),
        row("t5-reacher1d-kp0.1-kdtuned-pd_position", "pd_position", 0, [-3.5], env="reacher1d"),
        row("t5-reacher1d-kp10-pd_position", "pd_position", 0, [-0.5], env="reacher1d"),  # Kd from Kp: an extra
    ]
    cells = build_cells(rows)
    t = build_table("5", "paper", cells)
    assert [s.title for s in t.sections] == ["K_p = 0.001", "K_p = 0.1", "K_p = 1", "K_p = 10"]
    ref = t.refs["reacher1d"]  # one scale over every Kp, from the paper's rows only
    assert ref.best == CellKey("5", "reacher1d", "pd_position", 10.0, "kdtuned") and ref.random_return == -4.0
    by_kp = {s.kp: {ln.label: ln for ln in s.lines} for s in t.sections}
    for kp in paper.TABLE5_KP:  # the Kp-free rows: one cell of two seeds, in every column
        torque = by_kp[kp]["Direct Torque Cont. - Low Freq. (31.25Hz)"].stats
        assert torque.seeds == 2 and ref.score(torque.mean) == pytest.approx(200 / 3)
    assert ref.score(by_kp[0.1]["Fixed Cont. - PD Position"].stats.mean) == pytest.approx(50 / 3)
    assert by_kp[1.0]["Fixed Cont. - PD Position"].cell is None  # not run
    extra = by_kp[10.0]["Fixed Cont. - PD Position, K_d ∝ √K_p"]
    assert ref.score(extra.stats.mean) == pytest.approx(350 / 3) and extra.paper_r is None
    assert "Fixed Cont. - PD Position, K_d ∝ √K_p" not in by_kp[1.0]
    md = render_blocks(rows)["paper-table5"]
    assert "| Fixed Cont. - PD Position | not run | 16.7 ± 0 | not run | 100 ± 0 |" in md
    assert "| ↳ paper | 0 ± 0 | 13.5 ± 7.39 | 81.8 ± 2.81 | 100 ± 0.893 |" in md


def test_rows_whose_name_disagrees_with_their_fields_are_refused():
    bad = row("t3-hopper-pd_position", "torque_lf", 0, [1.0])
    with pytest.raises(ResultsError, match="does not end in"):
        build_cells([bad])
    with pytest.raises(ResultsError, match="env"):
        build_cells([row("t3-ant-random", "random", 0, [1.0], env="hopper")])


def test_blocks_in_a_hand_written_file_and_the_script(jsonl, tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# Results\n\nText kept.\n\n<!-- tables.py: paper-table3 -->\nold table\n<!-- /tables.py -->\n"
                      "\nMore text.\n")
    main = runpy.run_path(str(ROOT / "benchmarks" / "tables.py"), run_name="tables")["main"]
    out = tmp_path / "tables.md"
    assert main(["--results", str(jsonl.parent), "--out", str(out), "--update", str(readme)]) == 0
    text = readme.read_text()
    assert "old table" not in text and text.startswith("# Results\n\nText kept.\n") and text.endswith("More text.\n")
    block = render_blocks(read_rows([jsonl]))["paper-table3"]
    assert block.rstrip("\n") in text and block.rstrip("\n") in out.read_text()
    assert out.read_text() == render_document(read_rows([jsonl]), [jsonl.name])
    with pytest.raises(ResultsError, match="no table for the block"):
        fill_blocks("<!-- tables.py: cpu-table9 -->\n<!-- /tables.py -->", {})


def test_the_results_readme_holds_what_the_committed_jsonl_generates():
    readme = (RESULTS / "README.md").read_text()
    blocks = render_blocks(read_rows(sorted(RESULTS.glob("reproduce-*.jsonl"))))
    regenerate = "python benchmarks/tables.py --update benchmarks/results/README.md"
    assert fill_blocks(readme, blocks) == readme, f"the README's tables are not the jsonl's: run {regenerate}"


def curve(rho, means, stds, episodes=2):
    return {"step": list(range(len(rho))), "rho_steps": rho, "env_steps": [16 * x for x in rho],
            "return_mean": means, "return_std": stds, "episodes": [episodes] * len(rho),
            "alpha": [1.0] * len(rho), "section": [0] * len(rho)}


def test_learning_curve_figures_pool_each_rows_seeds_and_draw_random_as_its_level(tmp_path):
    rows = [
        row("t3-hopper-random", "random", 0, [-4, -2], curve=curve([0], [-3.0], [1.0])),
        row("t3-hopper-pd_position", "pd_position", 0, [1, 1], curve=curve([0, 100], [0.0, 2.0], [0.0, 0.0])),
        row("t3-hopper-pd_position", "pd_position", 1, [1, 1], curve=curve([0, 100], [2.0, 4.0], [0.0, 0.0])),
        row("t3-hopper-torque_lf", "torque_lf", 0, [0, 0]),  # no curve recorded: no line
        row("t3-hopper-evocontrol-full_state", "evocontrol", 0, [5, 5], variant="full_state", alpha=0.125,
            alpha_zero={"mean_return": 4.0, "returns": [4, 4], "alpha": 0.0},
            curve=curve([0, 50, 50], [1.0, 2.0, 6.0], [0.0, 1.0, 1.0])),  # before and after ES at rho 50
    ]
    (section,) = [s for s in build_table("3", "paper", build_cells(rows)).sections if s.env == "hopper"]
    lines = {ln.label: ln for ln in section_curves(section)}
    # Random is its evaluation's mean; the α = 0 line is the same runs (no curve of its own); torque_lf has none
    assert list(lines) == ["Fixed Cont. - PD Position", "Fixed Cont. - Random", "EvoControl (Full State)"]
    assert lines["Fixed Cont. - Random"].level == -3.0 and not lines["Fixed Cont. - Random"].curves
    xs, mean, std = pooled_curve(lines["Fixed Cont. - PD Position"].curves)
    # seed means 0 and 2 at rho 0 (each seed's 2 episodes tight): mean 1, pooled std sqrt((2*1 + 2*1) / 3)
    assert xs.tolist() == [0, 100] and mean.tolist() == [1.0, 3.0] and std == pytest.approx([math.sqrt(4 / 3)] * 2)
    xs, mean, _ = pooled_curve(lines["EvoControl (Full State)"].curves)
    assert xs.tolist() == [0, 50, 50] and mean.tolist() == [1.0, 2.0, 6.0]  # the ES phase is a vertical step

    results = tmp_path / "results"
    results.mkdir()
    (results / "reproduce-paper-cpu.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    main = runpy.run_path(str(ROOT / "benchmarks" / "tables.py"), run_name="tables")["main"]
    assert main(["--results", str(results), "--figures", str(tmp_path / "figures")]) == 0
    (png,) = (tmp_path / "figures").iterdir()
    assert png.name == "learning_curves-t3-hopper-paper-cpu.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_committed_figures_are_those_the_committed_jsonl_generates():
    plan = runpy.run_path(str(ROOT / "benchmarks" / "tables.py"), run_name="tables")["figure_plan"]
    expected = {name for name, _, _ in plan(read_rows(sorted(RESULTS.glob("reproduce-*.jsonl"))), None)}
    committed = {p.name for p in (RESULTS / "figures").glob("learning_curves-*.png")}
    regenerate = "python benchmarks/tables.py --figures benchmarks/results/figures"
    assert committed == expected, f"the figures are not the jsonl's: run {regenerate}"
