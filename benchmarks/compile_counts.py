"""A pytest plugin that counts the test suite's XLA compiles, per test: where CI's minutes go on a CPU, measured in
work (compiles and their seconds) rather than by a stopwatch on a machine whose speed drifts.

    EVOCTL_JAX_CACHE=$(mktemp -d) PYTHONPATH=benchmarks python -m pytest -q -p compile_counts
    python benchmarks/compile_counts.py [OUT]      # the summary: by file, by test, and programs one test compiled
                                                    # more than 3 times

Each pytest process (each xdist worker) writes OUT.<worker> (OUT: $COMPILE_COUNTS_OUT, default compile-counts.tsv),
one line per compile: test id, program name, seconds, from JAX's "Finished XLA compilation" log line (a persistent
cache hit writes none, so a fresh cache counts every program's first compile). A fixture's compiles are charged to
the first test that asked for it.
"""

from __future__ import annotations

import collections
import glob
import logging
import os
import re
import sys

_LINE = re.compile(r"Finished XLA compilation of (\S+) in ([0-9.]+) sec")
_DEFAULT_OUT = "compile-counts.tsv"
_test = ["<collection>"]
_compiles: list[tuple[str, str, float]] = []


class _CompileLog(logging.Handler):
    def emit(self, record):
        found = _LINE.search(record.getMessage())
        if found:
            _compiles.append((_test[0], found.group(1), float(found.group(2))))


def pytest_configure(config):
    import jax

    jax.config.update("jax_log_compiles", True)
    logging.getLogger("jax").addHandler(_CompileLog(level=logging.DEBUG))


def pytest_runtest_setup(item):
    _test[0] = item.nodeid


def pytest_unconfigure(config):
    out = os.environ.get("COMPILE_COUNTS_OUT", _DEFAULT_OUT)
    with open(f"{out}.{os.environ.get('PYTEST_XDIST_WORKER', 'main')}", "w") as f:
        f.writelines(f"{test}\t{name}\t{seconds}\n" for test, name, seconds in _compiles)


def summary(out: str, top: int = 25) -> str:
    rows = []
    for path in sorted(glob.glob(f"{out}.*")):
        with open(path) as f:
            rows += [(t, n, float(s)) for t, n, s in (line.rstrip("\n").split("\t") for line in f)]
    by_file, by_test, by_name = collections.Counter(), collections.defaultdict(lambda: [0, 0.0]), collections.Counter()
    for test, name, seconds in rows:
        by_file[test.split("::")[0]] += seconds
        by_test[test][0] += 1
        by_test[test][1] += seconds
        by_name[test, name] += 1
    lines = [f"{len(rows)} compiles, {sum(s for _, _, s in rows):.1f} s", "", "seconds by file:"]
    lines += [f"{s:8.1f}  {f}" for f, s in by_file.most_common(top)]
    lines += ["", "seconds, compiles by test:"]
    lines += [f"{s:8.1f} {n:5d}  {t}" for t, (n, s) in sorted(by_test.items(), key=lambda x: -x[1][1])[:top]]
    # A test compiling one program many times usually runs JAX eagerly, or closes over a value it could pass.
    lines += ["", "programs compiled more than 3 times in one test:"]
    lines += [f"{n:5d}  {name}  {test}" for (test, name), n in by_name.most_common(top) if n > 3]
    return "\n".join(lines)


if __name__ == "__main__":
    print(summary(sys.argv[1] if len(sys.argv) > 1 else os.environ.get("COMPILE_COUNTS_OUT", _DEFAULT_OUT)))
