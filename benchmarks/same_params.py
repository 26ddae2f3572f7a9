"""Are two runs' final states the same, bit for bit? Compares every array of the newest valid checkpoint of each
run directory (ρ's and β_NN's parameters, PGPE's state, optimiser state, keys, counters).

    python benchmarks/same_params.py RUN_A RUN_B

Prints one line per array that differs (its largest absolute difference) and exits 0 when all are equal, 1 when
some differ, 2 when a run has no checkpoint or the two states do not have the same structure.
"""

from __future__ import annotations

import argparse
import sys

import jax
import numpy as np

from evoctl.training import Run, RunDirError


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs=2)
    args = ap.parse_args(argv)
    states = []
    for d in args.runs:
        try:
            run, state, _ = Run.open(d)
        except RunDirError as err:
            print(err, file=sys.stderr)
            return 2
        if state is None:
            print(f"{d}: no valid checkpoint", file=sys.stderr)
            return 2
        states.append((run.progress(state), jax.tree_util.tree_flatten_with_path(jax.device_get(state))))
    (pa, (la, ta)), (pb, (lb, tb)) = states
    if ta != tb:
        print("the two states do not have the same structure", file=sys.stderr)
        return 2
    differ = 0
    for (path, a), (_, b) in zip(la, lb):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape or a.dtype != b.dtype or not np.array_equal(a, b):
            differ += 1
            diff = np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))) if a.shape == b.shape else float("nan")
            print(f"differs: {jax.tree_util.keystr(path)} (max |a - b| = {diff:.3g})")
    print(f"{len(la)} arrays, {differ} differ; A at {pa['phase']} (section {pa['section']}, {pa['units_done']} "
          f"units), B at {pb['phase']} (section {pb['section']}, {pb['units_done']} units)")
    return 1 if differ else 0


if __name__ == "__main__":
    raise SystemExit(main())
