"""Tables 3-5 from `reproduce.py`'s results: every table, in the paper's row order and labels, beside the paper's.

    python benchmarks/tables.py [--results benchmarks/results] [--budget paper|reduced ...] [--out FILE.md]
                                [--update FILE.md ...] [--figures DIR]

Reads every RESULTS/reproduce-<budget>-<device>.jsonl (the cells, statistics and Markdown are
`evoctl.eval.results`'). Without --out or --update it prints the whole document. --update rewrites the generated
blocks of a hand-written file in place: each `<!-- tables.py: BUDGET-tableN -->` ... `<!-- /tables.py -->` gets
that table (benchmarks/results/README.md has them). --figures writes the learning curves (the paper's Figures 3-12)
of every measured env of Tables 3 and 4 from the rows' periodic evaluations, one PNG per table, env, budget and
device: DIR/learning_curves-t<table>-<env>-<budget>-<device>.png.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from evoctl.eval.plots import plot_results_curves
from evoctl.eval.results import (
    build_cells,
    build_table,
    device_label,
    fill_blocks,
    read_rows,
    render_blocks,
    render_document,
    section_curves,
)

CURVE_TABLES = ("3", "4")  # Table 5's Kp columns are one env's sweep: its curves are the report's


def figure_plan(rows: list[dict], budgets: list[str] | None) -> list[tuple[str, str, list]]:
    """(file name, title, curve lines) of each (table, env, budget, device) that has a recorded curve."""
    cells = build_cells(rows)
    plan = []
    for budget in sorted(set(budgets) if budgets else {b for b, _ in cells}):
        for table in CURVE_TABLES:
            for section in build_table(table, budget, cells).sections:
                lines = section_curves(section)
                if not any(ln.curves for ln in lines):
                    continue
                devices = sorted({r.device for ln in section.lines if ln.cell for r in ln.cell.runs})
                title = f"{section.title}, Table {table}, budget {budget}, {' + '.join(map(device_label, devices))}"
                name = f"learning_curves-t{table}-{section.env}-{budget}-{'+'.join(devices)}.png"
                plan.append((name, title, lines))
    return plan


def write_figures(rows: list[dict], budgets: list[str] | None, out: Path) -> list[Path]:
    return [plot_results_curves(title, lines, out / name) for name, title, lines in figure_plan(rows, budgets)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--results", default="benchmarks/results", help="folder of reproduce-*.jsonl")
    ap.add_argument("--budget", nargs="+", default=None, help="budgets to show (default: every budget found)")
    ap.add_argument("--out", default=None, help="write the whole document here")
    ap.add_argument("--update", nargs="+", default=[], help="fill the generated blocks of these Markdown files")
    ap.add_argument("--figures", default=None, help="write the learning-curve figures into this folder")
    args = ap.parse_args(argv)

    paths = sorted(Path(args.results).glob("reproduce-*.jsonl"))
    if not paths:
        print(f"no reproduce-*.jsonl in {args.results}", file=sys.stderr)
        return 2
    rows = read_rows(paths)
    budgets = args.budget or None
    if args.out or not (args.update or args.figures):
        doc = render_document(rows, [p.name for p in paths], budgets)
        if args.out:
            Path(args.out).write_text(doc)
        else:
            sys.stdout.write(doc)
    blocks = render_blocks(rows, budgets)
    for f in map(Path, args.update):
        f.write_text(fill_blocks(f.read_text(), blocks))
        print(f"updated {f}", file=sys.stderr)
    if args.figures:
        for path in write_figures(rows, budgets, Path(args.figures)):
            print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
