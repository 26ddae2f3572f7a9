"""Tables 3-5 from `reproduce.py`'s results: every table, in the paper's row order and labels, beside the paper's.

    python benchmarks/tables.py [--results benchmarks/results] [--budget paper|reduced ...] [--out FILE.md]
                                [--update FILE.md ...]

Reads every RESULTS/reproduce-<budget>-<device>.jsonl (the cells, statistics and Markdown are
`evoctl.eval.results`'). Without --out or --update it prints the whole document. --update rewrites the generated
blocks of a hand-written file in place: each `<!-- tables.py: BUDGET-tableN -->` ... `<!-- /tables.py -->` gets
that table (benchmarks/results/README.md has them).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from evoctl.eval.results import fill_blocks, read_rows, render_blocks, render_document


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--results", default="benchmarks/results", help="folder of reproduce-*.jsonl")
    ap.add_argument("--budget", nargs="+", default=None, help="budgets to show (default: every budget found)")
    ap.add_argument("--out", default=None, help="write the whole document here")
    ap.add_argument("--update", nargs="+", default=[], help="fill the generated blocks of these Markdown files")
    args = ap.parse_args(argv)

    paths = sorted(Path(args.results).glob("reproduce-*.jsonl"))
    if not paths:
        print(f"no reproduce-*.jsonl in {args.results}", file=sys.stderr)
        return 2
    rows = read_rows(paths)
    budgets = args.budget or None
    if args.out or not args.update:
        doc = render_document(rows, [p.name for p in paths], budgets)
        if args.out:
            Path(args.out).write_text(doc)
        else:
            sys.stdout.write(doc)
    blocks = render_blocks(rows, budgets)
    for f in map(Path, args.update):
        f.write_text(fill_blocks(f.read_text(), blocks))
        print(f"updated {f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
