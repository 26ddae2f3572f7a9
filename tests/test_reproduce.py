"""benchmarks/reproduce.py end to end at its tiny budget: a cell's seeds train together and each gets a row with its
evaluations, loop split and wall time; a cell cut off mid-run (a time limit, a lost machine) continues from its
run directory's checkpoint to the same returns as the uninterrupted cell."""

from __future__ import annotations

import json
import random
import runpy
import signal
import tarfile
from pathlib import Path

import pytest

from evoctl.config import load_config
from evoctl.training import RunGroup
from evoctl.training.stop import Interrupted

ROOT = Path(__file__).resolve().parents[1]
CELL = "t3-reacher1d-evocontrol-full_state"
# The seeds of tests/test_seeds.py's group: the same batch of seeds, so the same compiled training programs (the
# test cache; its learning curve is a program apart).
SEEDS = [0, 1, 2]
ARGS = ["--budget", "tiny", "--table", "3", "--envs", "reacher1d", "--only", "evocontrol-full_state",
        "--seeds", *map(str, SEEDS)]

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def reproduce():
    return runpy.run_path(str(ROOT / "benchmarks" / "reproduce.py"), run_name="reproduce")


def rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "reproduce-tiny-cpu.jsonl").read_text().splitlines()]


def test_a_cut_off_cell_continues_from_its_checkpoint(reproduce, tmp_path, capsys):
    """The cell's group stopped after 5 units (SIGTERM's path: the last unit checkpointed), then the script: it goes
    on from unit 5 (a group resumed is the uninterrupted group bitwise: tests/test_seeds.py) and writes each seed's
    row. A third call finds every seed measured and trains nothing. The first attempt is recorded as one made beside
    3 other cells (`--jobs 4`): the rows report both attempts and the most cells the cell shared the device with."""
    cfg = load_config(None, reproduce["BUDGETS"]["tiny"] + ["env=reacher1d", "method=evocontrol",
                                                            "variant=full_state", f"seeds={SEEDS}"])
    asked = iter(range(1000))
    run_dir = tmp_path / "runs-tiny" / f"{CELL}-s{'-'.join(map(str, SEEDS))}"
    group = RunGroup.create(run_dir, cfg)
    reproduce["record_attempt"](run_dir, 4, None)
    with pytest.raises(Interrupted):
        group.train(should_stop=lambda: signal.SIGTERM if next(asked) >= 5 else None)
    capsys.readouterr()
    assert reproduce["main"]([*ARGS, "--out", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert "continue: " in out and "from " in out
    # progress while it trains: status lines named by the cell (one at each section's end and at the end)
    status = [line for line in err.splitlines() if line.startswith(f"{CELL}: ")]
    assert len(status) >= 2 and all("env steps" in line and line.count(CELL) == 1 for line in status)
    cut = rows(tmp_path)
    assert [r["name"] for r in cut] == [f"{CELL}-s{s}" for s in SEEDS]
    assert len({json.dumps(r["returns"]) for r in cut}) == len(SEEDS)  # a different evaluation each seed
    for r in cut:
        assert len(r["returns"]) == len(r["alpha_zero"]["returns"]) == 8  # eval.episodes, and again at alpha = 0
        assert r["resumed_after_s"] > 0 and r["seeds_together"] == len(SEEDS) and r["cells_at_once"] == 4
        assert r["attempts"] == [{"device": "cpu", "cells_at_once": 4, "from_s": 0.0},
                                 {"device": "cpu", "cells_at_once": 1, "from_s": r["resumed_after_s"]}]
        # every unit of the run, the first attempt's 5 among them: K = 4 sections, 4 x 2 updates, 3 x 2 generations
        assert (r["loop"]["ppo_count"], r["loop"]["es_count"]) == (8, 6)
    assert reproduce["main"]([*ARGS, "--out", str(tmp_path)]) == 0
    assert capsys.readouterr().out.count("skip (measured)") == len(SEEDS) == len(rows(tmp_path))


def test_unfinished_cells_are_packed_with_the_checkpoint_every_seed_has(tmp_path):
    pack = runpy.run_path(str(ROOT / "benchmarks" / "pack_runs.py"), run_name="pack_runs")["main"]
    runs, results = tmp_path / "runs", tmp_path / "results"
    for cell, counters in (("t3-ant-pd_position", {0: [4, 8], 1: [4, 8]}),  # finished: both rows below
                           ("t3-ant-evocontrol-full_state", {0: [12, 16, 20], 1: [12, 16]}),  # cut off
                           ("t3-ant-torque_hf", {0: [97], 1: [97]})):  # trained, cut off before its evaluations
        for seed, units in counters.items():
            ck = runs / f"{cell}-s0-1" / f"s{seed}" / "checkpoints"
            ck.mkdir(parents=True)
            for u in units:
                (ck / f"ckpt-{u:08d}.parquet").write_bytes(b"PAR1")
            (ck.parent / "metrics.parquet").write_bytes(b"PAR1")
        (runs / f"{cell}-s0-1" / "config.yaml").write_text("seeds: [0, 1]\n")
    results.mkdir()
    (results / "reproduce-paper-X.jsonl").write_text(
        "".join(json.dumps({"name": n}) + "\n" for n in ("t3-ant-pd_position-s0", "t3-ant-pd_position-s1",
                                                          "t3-ant-evocontrol-full_state-s0")))
    assert pack([str(runs), str(results), str(tmp_path / "out")]) == 0
    cell = "t3-ant-evocontrol-full_state-s0-1"
    # one archive a cell, and none for the finished one
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [f"unfinished-{cell}.tar.gz",
                                                                    "unfinished-t3-ant-torque_hf-s0-1.tar.gz"]
    with tarfile.open(tmp_path / "out" / f"unfinished-{cell}.tar.gz") as tar:
        names = sorted(tar.getnames())
    # unit 16 is the newest both seeds have (seed 0's unit 20 alone cannot be resumed as a group)
    assert names == [f"{cell}/config.yaml", f"{cell}/s0/checkpoints/ckpt-00000016.parquet", f"{cell}/s0/metrics.parquet",
                     f"{cell}/s1/checkpoints/ckpt-00000016.parquet", f"{cell}/s1/metrics.parquet"]
    assert pack([str(tmp_path / "nowhere"), str(results), str(tmp_path / "x")]) == 2


def test_an_archive_over_the_part_size_is_split_and_joins_back_to_the_cell(tmp_path):
    pack = runpy.run_path(str(ROOT / "benchmarks" / "pack_runs.py"), run_name="pack_runs")["main"]
    runs, results, out = tmp_path / "runs", tmp_path / "results", tmp_path / "out"
    cell = "t3-pusher-evocontrol-full_state-s0"
    ck = runs / cell / "s0" / "checkpoints"
    ck.mkdir(parents=True)
    payload = random.Random(0).randbytes(3 * 2**20)  # incompressible: the archive stays about 3 MiB
    (ck / "ckpt-00000008.parquet").write_bytes(payload)
    results.mkdir()
    assert pack([str(runs), str(results), str(out), "--part-mib", "1"]) == 0
    parts = sorted(p.name for p in out.iterdir())
    assert parts == [f"unfinished-{cell}.tar.gz.part{i:02d}" for i in range(4)]
    assert all((out / p).stat().st_size <= 2**20 for p in parts)
    joined = tmp_path / "joined.tar.gz"
    joined.write_bytes(b"".join((out / p).read_bytes() for p in parts))
    with tarfile.open(joined) as tar:
        member = tar.extractfile(f"{cell}/s0/checkpoints/ckpt-00000008.parquet")
        assert member.read() == payload


def test_split_alone_cuts_any_file_into_parts_that_join_back(tmp_path):
    """`--split` (part R packs the compilation cache with it): parts of at most the part size, joined in name order
    to the same bytes; a file that fits stays whole; a missing one is refused (exit 2)."""
    pack = runpy.run_path(str(ROOT / "benchmarks" / "pack_runs.py"), run_name="pack_runs")["main"]
    payload = random.Random(1).randbytes(2 * 2**20 + 5)
    big, small = tmp_path / "cache.tar.gz", tmp_path / "small.tar.gz"
    big.write_bytes(payload)
    small.write_bytes(b"fits")
    assert pack(["--split", str(big), "--part-mib", "1"]) == 0
    parts = sorted(tmp_path.glob("cache.tar.gz.part*"))
    assert [p.name for p in parts] == [f"cache.tar.gz.part{i:02d}" for i in range(3)] and not big.exists()
    assert all(p.stat().st_size <= 2**20 for p in parts)
    assert b"".join(p.read_bytes() for p in parts) == payload
    assert pack(["--split", str(small), "--part-mib", "1"]) == 0 and small.read_bytes() == b"fits"
    assert pack(["--split", str(tmp_path / "nowhere")]) == 2


def test_rows_kept_from_an_earlier_command_are_added_once_to_the_committed_ones(tmp_path):
    """Part R on a warm machine: the rows its earlier command wrote (kept beside the runs) that the committed jsonl
    lacks are appended, each row once, so a cell finished then is neither trained again nor packed as unfinished; a
    kept file with no committed counterpart (a new device) is copied."""
    pack = runpy.run_path(str(ROOT / "benchmarks" / "pack_runs.py"), run_name="pack_runs")["main"]
    kept, results = tmp_path / "kept", tmp_path / "results"
    kept.mkdir(), results.mkdir()
    rows = lambda *names: "".join(json.dumps({"name": n, "mean_return": len(n)}) + "\n" for n in names)  # noqa: E731
    (results / "reproduce-paper-H100.jsonl").write_text(rows("t3-ant-pd_position-s0", "t3-ant-pd_position-s1"))
    (kept / "reproduce-paper-H100.jsonl").write_text(rows("t3-ant-pd_position-s0", "t3-ant-pd_position-s1",
                                                          "t3-ant-pd_delta-s0"))
    (kept / "reproduce-paper-H200.jsonl").write_text(rows("t3-hopper-random-s0"))
    assert pack(["--merge-rows", str(kept), str(results)]) == 0
    assert pack(["--merge-rows", str(kept), str(results)]) == 0  # a second time adds nothing
    assert (results / "reproduce-paper-H100.jsonl").read_text() == rows(
        "t3-ant-pd_position-s0", "t3-ant-pd_position-s1", "t3-ant-pd_delta-s0")
    assert (results / "reproduce-paper-H200.jsonl").read_text() == rows("t3-hopper-random-s0")
    runs = tmp_path / "runs"
    (runs / "t3-ant-pd_delta-s0" / "s0").mkdir(parents=True)
    assert pack([str(runs), str(results), str(tmp_path / "out")]) == 0
    assert not (tmp_path / "out").exists()  # the kept row marks the cell finished: nothing packed
    assert pack(["--merge-rows", str(tmp_path / "nowhere"), str(results)]) == 2
