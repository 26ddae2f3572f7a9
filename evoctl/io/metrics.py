"""Scalar metrics: long-format parquet (source of truth) + optional TensorBoard.

`RUN_DIR/metrics.parquet` has columns `kind` (string, e.g. `"ppo"`,
`"es"`, `"eval"`), `step` (int64), `name` (string), `value`
(float64) and `wall_time` (float64, unix seconds).  Rows are buffered in
memory and `MetricsLogger.flush` atomically rewrites the whole file, so
the file on disk is always a complete snapshot (crash-safe, no appends to
repair).  Scalars are mirrored to TensorBoard (`RUN_DIR/tb`) as
`kind/name`; a logger opened with truncation (a resumed run) purges the
dropped steps from TensorBoard too, so each step shows once.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from evoctl.io.checkpoint import atomic_write_table

METRICS_FILE = "metrics.parquet"
TB_DIR = "tb"
METRICS_VERSION = "1"
KEY_METRICS_VERSION = b"evoctl.metrics_version"

SCHEMA = pa.schema(
    [
        ("kind", pa.string()),
        ("step", pa.int64()),
        ("name", pa.string()),
        ("value", pa.float64()),
        ("wall_time", pa.float64()),
    ],
    metadata={KEY_METRICS_VERSION: METRICS_VERSION.encode()},
)
COLUMNS = tuple(SCHEMA.names)

# The learning curve (Figures 3-12): rows of kind "eval", one step (units done) per evaluated state, with these names.
CURVE_KIND = "eval"
CURVE_NAMES = ("rho_steps", "env_steps", "return_mean", "return_std", "episodes", "alpha", "section")

__all__ = ["CURVE_KIND", "CURVE_NAMES", "MetricsError", "MetricsLogger", "read_curve", "read_metrics",
           "read_metrics_table"]


class MetricsError(Exception):
    """metrics.parquet exists but cannot be read (message names the file)."""


def _load_table(path: Path) -> pa.Table:
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError, ValueError) as e:
        msg = " ".join(str(e).split())[:200]
        raise MetricsError(f"{path}: unreadable metrics file: {msg}") from None
    missing = [c for c in COLUMNS if c not in table.column_names]
    if missing:
        raise MetricsError(f"{path}: not an evoctl metrics file (missing columns {missing})")
    try:
        return table.select(list(COLUMNS)).cast(SCHEMA)
    except (pa.ArrowException, ValueError) as e:
        raise MetricsError(f"{path}: metrics columns have unexpected types: {e}") from None


def read_metrics_table(run_dir: str | os.PathLike) -> pa.Table:
    """`RUN_DIR/metrics.parquet` as a pyarrow Table (empty table if absent)."""
    path = Path(run_dir) / METRICS_FILE
    if not path.exists():
        return SCHEMA.empty_table()
    return _load_table(path)


def read_metrics(
    run_dir: str | os.PathLike, kind: str | None = None, name: str | None = None
) -> list[dict[str, Any]]:
    """Rows of `RUN_DIR/metrics.parquet` as dicts, optionally filtered by kind/name."""
    rows = read_metrics_table(run_dir).to_pylist()
    if kind is not None:
        rows = [r for r in rows if r["kind"] == kind]
    if name is not None:
        rows = [r for r in rows if r["name"] == name]
    return rows


def read_curve(run_dir: str | os.PathLike) -> dict[str, np.ndarray]:
    """The run's learning curve: {"step": units done, and each of CURVE_NAMES}, arrays in training order (empty
    arrays where the run has none)."""
    points: dict[int, dict[str, float]] = {}
    for r in read_metrics(run_dir, kind=CURVE_KIND):
        points.setdefault(int(r["step"]), {})[r["name"]] = r["value"]
    steps = sorted(s for s, v in points.items() if all(n in v for n in CURVE_NAMES))
    out = {"step": np.asarray(steps, np.int64)}
    for n in CURVE_NAMES:
        out[n] = np.asarray([points[s][n] for s in steps], np.float64)
    return out


def _to_float(name: str, v: Any) -> float:
    if isinstance(v, (bool, np.bool_)):
        return float(v)
    try:
        arr = np.asarray(v)
    except Exception:  # pragma: no cover
        arr = None
    if arr is None or arr.shape != () or arr.dtype.kind not in "biuf":
        raise TypeError(f"metric {name!r} must be a real scalar, got {type(v).__name__}")
    return float(arr)


class MetricsLogger:
    """Buffered scalar logger for one run directory.

    `log(kind, step, values)` buffers rows; `flush()` atomically rewrites
    `RUN_DIR/metrics.parquet` with *all* rows (previous + new) and flushes
    TensorBoard.  On construction existing rows are loaded so a resumed run
    appends; `truncate_after={kind: step}` drops existing rows of that kind
    with `step > truncate_after[kind]` (rows of other kinds are kept).
    The truncation hits the parquet file at the next `flush`.  TensorBoard's
    event files are append-only: the new event file starts with tensorboardX's
    `purge_step` (the smallest dropped step), which makes TensorBoard discard
    every earlier event at or after it, and the kept rows at or after it are
    written again, so TensorBoard shows what the parquet file holds.
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        tensorboard: bool = True,
        truncate_after: Mapping[str, int] | None = None,
    ) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.run_dir / METRICS_FILE
        self._lock = threading.Lock()
        self._cols: dict[str, list] = {c: [] for c in COLUMNS}
        self._dirty = False
        self._closed = False

        if self.path.exists():
            existing = _load_table(self.path)
            if truncate_after:
                existing = self._truncate(existing, truncate_after)
                self._dirty = True
            for c in COLUMNS:
                self._cols[c] = existing.column(c).to_pylist()

        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            purge = min(int(s) for s in truncate_after.values()) + 1 if truncate_after else None
            # Event files are named by the second they were opened in, and an existing name is overwritten: the
            # suffix keeps two sessions of the same second apart, in order.
            self._tb = SummaryWriter(str(self.run_dir / TB_DIR), purge_step=purge,
                                     filename_suffix=f".{time.time_ns()}")
            if purge is not None:
                for kind, step, name, value, wt in zip(*(self._cols[c] for c in COLUMNS)):
                    if step >= purge:  # kept, but purged from TensorBoard: shown again
                        self._tb.add_scalar(f"{kind}/{name}", value, step, walltime=wt)

    @staticmethod
    def _truncate(table: pa.Table, truncate_after: Mapping[str, int]) -> pa.Table:
        kinds = table.column("kind").to_pylist()
        steps = table.column("step").to_pylist()
        mask = [not (k in truncate_after and s > int(truncate_after[k])) for k, s in zip(kinds, steps)]
        return table.filter(pa.array(mask, pa.bool_()))

    def __len__(self) -> int:
        return len(self._cols["kind"])

    def log(self, kind: str, step: int, values: Mapping[str, Any], wall_time: float | None = None) -> None:
        """Buffer one row per `values` entry (value stored as float64)."""
        if self._closed:
            raise RuntimeError("MetricsLogger is closed")
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"kind must be a non-empty string, got {kind!r}")
        step = int(step)
        wt = time.time() if wall_time is None else float(wall_time)
        items = [(str(n), _to_float(str(n), v)) for n, v in values.items()]
        with self._lock:
            for n, v in items:
                self._cols["kind"].append(kind)
                self._cols["step"].append(step)
                self._cols["name"].append(n)
                self._cols["value"].append(v)
                self._cols["wall_time"].append(wt)
            self._dirty = self._dirty or bool(items)
        if self._tb is not None:
            for n, v in items:
                self._tb.add_scalar(f"{kind}/{n}", v, step, walltime=wt)

    def steps(self, kind: str) -> set[int]:
        """The steps that have rows of `kind` (kept from before, or logged since)."""
        with self._lock:
            return {s for k, s in zip(self._cols["kind"], self._cols["step"]) if k == kind}

    def table(self) -> pa.Table:
        """All rows (existing + buffered) as a pyarrow Table."""
        with self._lock:
            return pa.table({c: list(self._cols[c]) for c in COLUMNS}, schema=SCHEMA)

    def flush(self) -> None:
        """Atomically rewrite metrics.parquet with all rows; flush TensorBoard."""
        with self._lock:
            if self._dirty:
                table = pa.table({c: self._cols[c] for c in COLUMNS}, schema=SCHEMA)
                atomic_write_table(self.path, table)
                self._dirty = False
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        if self._closed:
            return
        try:
            self.flush()
        finally:
            self._closed = True
            if self._tb is not None:
                self._tb.close()
                self._tb = None

    def __enter__(self) -> "MetricsLogger":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
