"""The run directories of the cells reproduce.py has not finished, packed to go on elsewhere (another machine, a
later time slot): one .tar.gz a cell, holding its configs, metrics and, of each seed, the checkpoint of the newest
unit every seed has (what `RunGroup.open` resumes from; the older ones stay behind). A cell an archive keeps each
file small where transfers limit a file's size: a large cell (HumanoidStandup's checkpoints are hundreds of MiB)
then holds back itself alone, not every cell beside it. An archive larger than --part-mib (15 MiB: transfers refuse
files over 16 MiB) is split into unfinished-<cell dir>.tar.gz.part00, .part01, ... to be joined before unpacking.

    python benchmarks/pack_runs.py RUNS_DIR RESULTS_DIR OUT_DIR   # writes OUT_DIR/unfinished-<cell dir>.tar.gz
    python benchmarks/pack_runs.py --split ARCHIVE                  # splits any other file the same way
    python benchmarks/pack_runs.py --merge-rows KEPT_DIR RESULTS_DIR  # appends KEPT_DIR's rows RESULTS_DIR lacks

A cell (RUNS_DIR/<cell>-s<seeds>/) is finished when each of its seeds has a row in one of RESULTS_DIR's
reproduce-*.jsonl files. Unpack each with `tar -xzf ARCHIVE -C RUNS_DIR` (split ones with
`cat ARCHIVE.part?? | tar -xzf - -C RUNS_DIR`) and run reproduce.py with that --runs-dir:
those cells continue where they stopped. Prints what it packed; writes no archive when every cell is finished.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tarfile
from pathlib import Path

CELL_DIR = re.compile(r"^(?P<cell>.+)-s(?P<seeds>\d+(?:-\d+)*)$")
CHECKPOINT = re.compile(r"^ckpt-(\d+)\.parquet$")


def row_names(text: str) -> set[str]:
    return {json.loads(line)["name"] for line in text.splitlines() if line.strip()}


def measured_rows(results: Path) -> set[str]:
    names = set()
    for path in results.glob("reproduce-*.jsonl"):
        names |= row_names(path.read_text())
    return names


def unfinished(runs: Path, rows: set[str]) -> list[tuple[Path, list[int]]]:
    out = []
    for d in sorted(p for p in runs.iterdir() if p.is_dir()):
        m = CELL_DIR.match(d.name)
        if m is None:
            continue
        seeds = [int(s) for s in m["seeds"].split("-")]
        if any(f"{m['cell']}-s{s}" not in rows for s in seeds):
            out.append((d, seeds))
    return out


def files_to_keep(cell_dir: Path, seeds: list[int]) -> list[Path]:
    """Everything but the checkpoints, and of those the newest unit common to every seed's directory."""
    counters = []
    for s in seeds:
        ck = cell_dir / f"s{s}" / "checkpoints"
        counters.append({int(m[1]): p for p in ck.glob("ckpt-*.parquet") if (m := CHECKPOINT.match(p.name))})
    common = set.intersection(*(set(c) for c in counters)) if counters else set()
    keep = {c[max(common)] for c in counters} if common else set()
    return [p for p in sorted(cell_dir.rglob("*")) if p.is_file() and (p.parent.name != "checkpoints" or p in keep)]


def merge_rows(kept: Path, results: Path) -> int:
    """Appends to each RESULTS reproduce-*.jsonl the rows of KEPT's file of the same name that it lacks (by row
    name), and copies a KEPT file it has no counterpart for: a machine's rows from an earlier command, which the
    committed files may not hold yet. Without them a cell finished there would be trained again, or packed as
    unfinished. Returns the number of rows added."""
    added = 0
    for kept_file in sorted(kept.glob("reproduce-*.jsonl")):
        target = results / kept_file.name
        text = target.read_text() if target.exists() else ""
        have = row_names(text)
        new = [line for line in kept_file.read_text().splitlines()
               if line.strip() and json.loads(line)["name"] not in have]
        if new:
            target.write_text(text + ("" if not text or text.endswith("\n") else "\n") + "\n".join(new) + "\n")
            added += len(new)
    return added


def split(path: Path, part_bytes: int) -> list[Path]:
    """PATH itself when it fits in part_bytes, else PATH.part00, .part01, ... (each at most part_bytes) in its place."""
    if path.stat().st_size <= part_bytes:
        return [path]
    parts = []
    with path.open("rb") as whole:
        while chunk := whole.read(part_bytes):
            parts.append(path.with_name(f"{path.name}.part{len(parts):02d}"))
            parts[-1].write_bytes(chunk)
    path.unlink()
    return parts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", type=Path, nargs="?")
    ap.add_argument("results", type=Path, nargs="?")
    ap.add_argument("out", type=Path, nargs="?", help="folder for the archives, unfinished-<cell dir>.tar.gz")
    ap.add_argument("--part-mib", type=float, default=15.0, help="split archives larger than this (MiB)")
    ap.add_argument("--split", type=Path, metavar="ARCHIVE",
                    help="only split ARCHIVE in place, as the cells' archives are (e.g. a compilation cache's)")
    ap.add_argument("--merge-rows", type=Path, metavar="KEPT_DIR",
                    help="only append KEPT_DIR's rows that the jsonl files in RESULTS_DIR (the first argument) lack")
    args = ap.parse_args(argv)
    if args.merge_rows is not None:
        results_dir = args.runs  # the one positional argument this mode takes
        if not args.merge_rows.is_dir() or results_dir is None or not results_dir.is_dir():
            print("pack_runs.py: --merge-rows KEPT_DIR RESULTS_DIR: both must be folders", file=sys.stderr)
            return 2
        print(f"rows kept from an earlier command: {merge_rows(args.merge_rows, results_dir)} added")
        return 0
    if args.split is not None:
        if not args.split.is_file():
            print(f"pack_runs.py: --split: {args.split}: no such file", file=sys.stderr)
            return 2
        size_mib = args.split.stat().st_size / 2**20
        parts = split(args.split, int(args.part_mib * 2**20))
        print(f"{args.split}: {size_mib:.1f} MiB" + ("" if parts == [args.split] else f" in {len(parts)} parts"))
        return 0
    if args.out is None:
        ap.error("RUNS_DIR RESULTS_DIR OUT_DIR are required (or --split ARCHIVE)")
    if not args.runs.is_dir():
        print(f"pack_runs.py: {args.runs}: no such runs directory", file=sys.stderr)
        return 2
    cells = unfinished(args.runs, measured_rows(args.results))
    if not cells:
        print("every cell is finished: nothing to pack")
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    for cell_dir, seeds in cells:
        archive = args.out / f"unfinished-{cell_dir.name}.tar.gz"
        with tarfile.open(archive, "w:gz") as tar:
            for f in files_to_keep(cell_dir, seeds):
                tar.add(f, arcname=str(f.relative_to(args.runs)))
        size_mib = archive.stat().st_size / 2**20
        parts = split(archive, int(args.part_mib * 2**20))
        where = archive if parts == [archive] else f"{len(parts)} parts {archive}.part00.."
        print(f"packed: {cell_dir.name} in {where} ({size_mib:.1f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
