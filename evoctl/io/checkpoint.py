"""Pickle-free checkpoints: one parquet file per training state.

A training state is a handful of named *groups* (`"ppo"`, `"pgpe"`,
`"beta"`, `"loop"`, ...), each an arbitrary JAX/numpy pytree (nested
dicts, lists/tuples, flax `struct.dataclass`es, optax NamedTuple states).
`save_checkpoint` writes ONE parquet file with one row per array leaf:

column      arrow type       content
----------  ---------------  --------------------------------------------------
`group`     string           group name
`path`      string           stable key path inside the group, `/`-joined,
                             e.g. `params/Dense_0/kernel`, `0/mu/w`
`dtype`     string           numpy dtype name (`float32`, `uint32`, ...);
                             typed PRNG keys are stored as `key<fry>` with
                             their raw `uint32` key data
`shape`     list<int64>      array shape (`[]` for scalars)
`data`      large_binary     raw little-endian C-order bytes
`crc32`     int64            zlib.crc32 of `data` (integrity check)

File-level (arrow schema) metadata holds `evoctl.format_version` (`"1"`),
`evoctl.metadata` (JSON of the caller's metadata: resolved config,
progress, ...) and `evoctl.groups` (JSON list of group names, so that empty
groups survive a round trip).

Loading never executes code: the file is parsed by pyarrow and every leaf is
rebuilt with `np.frombuffer`.  Every failure mode (missing / empty /
truncated / not-Parquet file, foreign schema, newer format, bad CRC,
template mismatch) raises `CheckpointError` with a one-line message that
names the file; its `reason` is that message without the path.

Writes are atomic (a temp file in the same directory, fsynced, then
`os.replace`d onto the name), so a file under a checkpoint's name is always
complete.  A write that fails (a full disk, a read-only volume, an I/O error)
removes its temp file, leaves any earlier file of that name as it was, and
raises `WriteError`, an `OSError` whose one-line message names the file and
the error.
"""

from __future__ import annotations

import errno
import json
import logging
import math
import os
import re
import tempfile
import zlib
from pathlib import Path
from typing import Any, Iterable, Mapping, NamedTuple

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

log = logging.getLogger(__name__)

FORMAT_VERSION = "1"
KEY_FORMAT_VERSION = b"evoctl.format_version"
KEY_METADATA = b"evoctl.metadata"
KEY_GROUPS = b"evoctl.groups"
# Key under which `CheckpointManager` records counter/score in metadata.
MANAGER_KEY = "evoctl.checkpoint"

COLUMNS = ("group", "path", "dtype", "shape", "data", "crc32")
PARQUET_MAGIC = b"PAR1"

__all__ = [
    "CheckpointError",
    "CheckpointManager",
    "LoadedCheckpoint",
    "WriteError",
    "atomic_write_table",
    "load_checkpoint",
    "read_metadata",
    "render_key_path",
    "save_checkpoint",
]


class CheckpointError(Exception):
    """A checkpoint file could not be read/validated (message names the file; `reason` is the rest)."""

    def __init__(self, message: str, path: Path | None = None, reason: str | None = None):
        super().__init__(message)
        self.path = path
        self.reason = message if reason is None else reason


class WriteError(OSError):
    """A file (a checkpoint, the metrics) could not be written: one line naming the file and the error. The file
    under that name, if any, is the complete earlier version."""

    def __init__(self, path: Path, cause: OSError):
        super().__init__(f"cannot write {path}: {_describe_os_error(cause)}")
        self.errno = cause.errno  # str() stays the one line above
        self.path = path


def _describe_os_error(err: OSError) -> str:
    """`No space left on device (ENOSPC)`, or the error's own text where it has no errno."""
    if err.errno is not None and err.errno in errno.errorcode:
        return f"{os.strerror(err.errno)} ({errno.errorcode[err.errno]})"
    return _one_line(err)


# ---------------------------------------------------------------------------
# atomic write
# ---------------------------------------------------------------------------


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. platforms without dir fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def atomic_write_table(path: str | os.PathLike, table: pa.Table, **write_kwargs: Any) -> Path:
    """Write `table` as parquet to `path` atomically.

    Writes to a hidden temp file (`.NAME.XXXX.tmp`) in the same directory,
    flushes + fsyncs it, `os.replace`s it onto `path` and fsyncs the
    directory.  On any exception the temp file is removed and `path` is left
    untouched (either absent or the previous complete version); an `OSError`
    (ENOSPC, EROFS, EIO, ...) comes back as `WriteError` naming `path`.
    """
    path = Path(path)
    directory = path.parent
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    except OSError as err:
        raise WriteError(path, err) from err
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as f:
            pq.write_table(table, f, **write_kwargs)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        except OSError:  # pragma: no cover
            log.warning("could not remove temp file %s", tmp)
        if isinstance(err, OSError) and not isinstance(err, WriteError):
            raise WriteError(path, err) from err
        raise
    _fsync_dir(directory)
    return path


# ---------------------------------------------------------------------------
# pytree <-> rows
# ---------------------------------------------------------------------------


def _escape(s: str) -> str:
    return s.replace("%", "%25").replace("/", "%2F")


def _render_key(k: Any) -> str:
    from jax import tree_util as tu

    if isinstance(k, tu.DictKey):
        return _escape(str(k.key))
    if isinstance(k, tu.SequenceKey):
        return str(k.idx)
    if isinstance(k, tu.GetAttrKey):
        return _escape(k.name)
    if isinstance(k, tu.FlattenedIndexKey):
        return str(k.key)
    return _escape(str(k))  # pragma: no cover - unknown custom key type


def render_key_path(key_path: Iterable[Any]) -> str:
    """Stable `/`-joined rendering of a JAX key path (`""` for the root).

    `"/"` and `"%"` inside dict keys / attribute names are percent-escaped.
    """
    return "/".join(_render_key(k) for k in key_path)


def _flatten(tree: Any) -> tuple[list[tuple[str, Any]], Any]:
    import jax

    leaves_with_path, treedef = jax.tree_util.tree_flatten_with_path(tree)
    return [(render_key_path(kp), leaf) for kp, leaf in leaves_with_path], treedef


def _is_prng_key_dtype(dtype: Any) -> bool:
    try:
        import jax

        return bool(jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key))
    except Exception:  # pragma: no cover
        return False


def _is_numeric_dtype(dtype: np.dtype) -> bool:
    if dtype.kind in "biufc":
        return True
    # ml_dtypes extension types (bfloat16, float8_*, int4, ...) report kind 'V'
    return dtype.kind == "V" and dtype.fields is None and getattr(dtype.type, "__module__", "").startswith("ml_dtypes")


def _leaf_to_numpy(leaf: Any) -> tuple[str, np.ndarray]:
    """Return (dtype name, little-endian contiguous ndarray) for a leaf."""
    dtype = getattr(leaf, "dtype", None)
    if dtype is not None and _is_prng_key_dtype(dtype):
        import jax

        return str(dtype), np.asarray(jax.random.key_data(leaf))
    if isinstance(leaf, (bool, int, float, complex, np.generic, np.ndarray)) or hasattr(leaf, "__array__"):
        arr = np.asarray(leaf)
    else:
        raise TypeError(f"unsupported pytree leaf of type {type(leaf).__name__}: {leaf!r:.80}")
    if not _is_numeric_dtype(arr.dtype):
        raise TypeError(f"unsupported leaf dtype {arr.dtype!r} (only numeric/bool arrays)")
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    return arr.dtype.name, arr


def _parse_dtype(name: str) -> np.dtype:
    try:
        return np.dtype(name)
    except TypeError:
        import ml_dtypes  # ships with jax

        return np.dtype(getattr(ml_dtypes, name))


class _Leaf(NamedTuple):
    dtype: str
    shape: tuple[int, ...]
    array: np.ndarray  # numpy; for typed PRNG keys the raw uint32 key data


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, os.PathLike):
        return os.fspath(o)
    if isinstance(o, (set, frozenset)):
        return sorted(o)
    if hasattr(o, "model_dump"):  # pydantic models
        return o.model_dump(mode="json")
    if hasattr(o, "__array__"):
        return np.asarray(o).tolist()
    raise TypeError(f"metadata value of type {type(o).__name__} is not JSON serialisable")


# ---------------------------------------------------------------------------
# save / load
# ---------------------------------------------------------------------------


def _build_table(groups: Mapping[str, Any], metadata: Mapping[str, Any]) -> pa.Table:
    col_group: list[str] = []
    col_path: list[str] = []
    col_dtype: list[str] = []
    col_shape: list[list[int]] = []
    col_data: list[bytes] = []
    col_crc: list[int] = []
    for gname, tree in groups.items():
        if not isinstance(gname, str) or not gname:
            raise ValueError(f"group names must be non-empty strings, got {gname!r}")
        seen: set[str] = set()
        for p, leaf in _flatten(tree)[0]:
            if p in seen:  # pragma: no cover - only via pathological keys
                raise ValueError(f"duplicate leaf path {p!r} in group {gname!r}")
            seen.add(p)
            try:
                dname, arr = _leaf_to_numpy(leaf)
            except TypeError as e:
                raise TypeError(f"group {gname!r} leaf {p!r}: {e}") from None
            data = np.ascontiguousarray(arr).tobytes()
            col_group.append(gname)
            col_path.append(p)
            col_dtype.append(dname)
            col_shape.append([int(d) for d in arr.shape])
            col_data.append(data)
            col_crc.append(zlib.crc32(data))
    try:
        meta_json = json.dumps(dict(metadata), default=_json_default, sort_keys=True)
    except (TypeError, ValueError) as e:
        raise TypeError(f"checkpoint metadata is not JSON serialisable: {e}") from None
    schema = pa.schema(
        [
            ("group", pa.string()),
            ("path", pa.string()),
            ("dtype", pa.string()),
            ("shape", pa.list_(pa.int64())),
            ("data", pa.large_binary()),
            ("crc32", pa.int64()),
        ],
        metadata={
            KEY_FORMAT_VERSION: FORMAT_VERSION.encode(),
            KEY_METADATA: meta_json.encode(),
            KEY_GROUPS: json.dumps(list(groups.keys())).encode(),
        },
    )
    return pa.table(
        [col_group, col_path, col_dtype, col_shape, col_data, col_crc], schema=schema
    )


def save_checkpoint(path: str | os.PathLike, groups: Mapping[str, Any], metadata: Mapping[str, Any]) -> Path:
    """Atomically write `groups` (name -> pytree) and JSON `metadata` to `path`."""
    table = _build_table(groups, metadata)
    # zstd rather than pyarrow's default snappy: a Humanoid checkpoint (mostly PPO's env states as mjx.Data, many
    # of its arrays mostly zeros) is 14.6 MB instead of 17.7, and pyarrow reads it in 0.06 s instead of 0.31
    # (2-core CPU); any Parquet reader decompresses it, and older snappy checkpoints read as before.
    return atomic_write_table(path, table, compression="zstd", compression_level=3)


def _err(path: Path, msg: str) -> CheckpointError:
    return CheckpointError(f"{path}: {msg}", path, msg)


def _check_file_meta(path: Path, schema: pa.Schema) -> dict[bytes, bytes]:
    meta = dict(schema.metadata or {})
    if KEY_FORMAT_VERSION not in meta:
        raise _err(path, "not an evoctl checkpoint (no evoctl.format_version in parquet metadata)")
    version = meta[KEY_FORMAT_VERSION].decode(errors="replace")
    if version != FORMAT_VERSION:
        if version.isdigit() and int(version) > int(FORMAT_VERSION):
            raise _err(path, f"newer format: format_version {version!r}, written by a newer evoctl "
                             f"(this one reads {FORMAT_VERSION!r})")
        raise _err(path, f"unsupported checkpoint format_version {version!r} (this evoctl reads {FORMAT_VERSION!r})")
    missing = [c for c in COLUMNS if c not in schema.names]
    if missing:
        raise _err(path, f"not an evoctl checkpoint (missing columns {missing})")
    if KEY_METADATA not in meta:
        raise _err(path, "checkpoint has no evoctl.metadata")
    return meta


def _open_schema(path: Path) -> pa.Schema:
    if not path.exists():
        raise _err(path, "checkpoint file does not exist")
    if path.is_dir():
        raise _err(path, "checkpoint path is a directory")
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:  # Parquet starts and ends with its magic: which end is missing says why
            head = f.read(len(PARQUET_MAGIC))
            f.seek(max(size - len(PARQUET_MAGIC), 0))
            tail = f.read(len(PARQUET_MAGIC))
    except OSError as e:
        raise _err(path, f"cannot read: {_describe_os_error(e)}") from None
    if size == 0:
        raise _err(path, "empty (zero-byte file)")
    if head != PARQUET_MAGIC:
        raise _err(path, f"not a Parquet file (it does not start with {PARQUET_MAGIC!r})")
    if tail != PARQUET_MAGIC or size < 2 * len(PARQUET_MAGIC):
        raise _err(path, f"truncated: {size} bytes and no Parquet footer (a write cut short?)")
    try:
        return pq.read_schema(path)
    except (pa.ArrowException, OSError, ValueError) as e:
        raise _err(path, f"corrupt Parquet footer: {_one_line(e)}") from None


def _one_line(e: BaseException) -> str:
    s = " ".join(str(e).split())
    return s[:200] if s else type(e).__name__


def _decode_metadata(path: Path, meta: Mapping[bytes, bytes]) -> dict:
    try:
        out = json.loads(meta[KEY_METADATA].decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _err(path, f"corrupt evoctl.metadata JSON: {_one_line(e)}") from None
    if not isinstance(out, dict):
        raise _err(path, "evoctl.metadata is not a JSON object")
    return out


def read_metadata(path: str | os.PathLike) -> dict:
    """Return only the checkpoint's metadata dict (reads the parquet footer only)."""
    path = Path(path)
    schema = _open_schema(path)
    meta = _check_file_meta(path, schema)
    return _decode_metadata(path, meta)


def _read_leaves(path: Path) -> tuple[dict[str, dict[str, _Leaf]], dict]:
    schema = _open_schema(path)
    meta = _check_file_meta(path, schema)
    metadata = _decode_metadata(path, meta)
    try:
        group_names = json.loads(meta.get(KEY_GROUPS, b"[]").decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise _err(path, f"corrupt evoctl.groups JSON: {_one_line(e)}") from None
    try:
        table = pq.read_table(path, columns=list(COLUMNS))
        cols = {c: table.column(c).to_pylist() for c in COLUMNS}
    except (pa.ArrowException, OSError, ValueError) as e:
        raise _err(path, f"could not read checkpoint data (truncated or corrupt?): {_one_line(e)}") from None

    groups: dict[str, dict[str, _Leaf]] = {str(g): {} for g in group_names}
    for g, p, dname, shape, data, crc in zip(*(cols[c] for c in COLUMNS)):
        where = f"leaf {g}:{p!r}"
        if g is None or p is None or dname is None or shape is None or data is None:
            raise _err(path, f"{where}: null field")
        if crc is not None and zlib.crc32(data) != crc:
            raise _err(path, f"{where}: bad CRC (crc32 mismatch: corrupt data)")
        shape_t = tuple(int(d) for d in shape)
        is_key = dname.startswith("key<")
        try:
            np_dtype = np.dtype(np.uint32) if is_key else _parse_dtype(dname)
        except (TypeError, AttributeError):
            raise _err(path, f"{where}: unknown dtype {dname!r}") from None
        n = math.prod(shape_t)
        if any(d < 0 for d in shape_t) or n * np_dtype.itemsize != len(data):
            raise _err(path, f"{where}: {len(data)} bytes do not match dtype {dname} shape {list(shape_t)}")
        arr = np.frombuffer(data, dtype=np_dtype.newbyteorder("<")).astype(np_dtype, copy=True).reshape(shape_t)
        grp = groups.setdefault(g, {})
        if p in grp:
            raise _err(path, f"{where}: duplicate leaf")
        grp[p] = _Leaf(dname, shape_t, arr)
    return groups, metadata


_PY_KIND = {bool: "b", int: "iu", float: "f", complex: "c"}


def _template_leaf_sig(leaf: Any) -> tuple[str, tuple[int, ...]] | None:
    """(dtype name, shape) of a template leaf; None for python scalars (lenient)."""
    if type(leaf) in _PY_KIND:
        return None
    dtype = getattr(leaf, "dtype", None)
    shape = getattr(leaf, "shape", None)
    if dtype is not None and shape is not None:
        if _is_prng_key_dtype(dtype):
            return str(dtype), tuple(shape)  # key-array shape; compared specially
        return np.dtype(dtype).name, tuple(int(d) for d in shape)
    return _leaf_to_numpy(leaf)[0], np.shape(leaf)


def _restore_leaf(path: Path, gname: str, p: str, tmpl: Any, stored: _Leaf) -> Any:
    where = f"leaf {gname}:{p!r}"
    if type(tmpl) in _PY_KIND:
        kind = _PY_KIND[type(tmpl)]
        if stored.shape != () or stored.array.dtype.kind not in kind:
            raise _err(
                path,
                f"{where}: stored {stored.dtype}{list(stored.shape)} does not match python "
                f"{type(tmpl).__name__} scalar in template",
            )
        return type(tmpl)(stored.array.item())
    dtype = getattr(tmpl, "dtype", None)
    if dtype is not None and _is_prng_key_dtype(dtype):
        import jax

        if stored.dtype != str(dtype):
            raise _err(path, f"{where}: dtype mismatch (file {stored.dtype}, template {dtype})")
        key = jax.random.wrap_key_data(stored.array, impl=jax.random.key_impl(tmpl))
        if tuple(key.shape) != tuple(tmpl.shape):
            raise _err(path, f"{where}: shape mismatch (file {list(key.shape)}, template {list(tmpl.shape)})")
        return key
    want_dtype, want_shape = _template_leaf_sig(tmpl)  # type: ignore[misc]
    if stored.dtype != want_dtype:
        raise _err(path, f"{where}: dtype mismatch (file {stored.dtype}, template {want_dtype})")
    if stored.shape != tuple(want_shape):
        raise _err(path, f"{where}: shape mismatch (file {list(stored.shape)}, template {list(want_shape)})")
    if isinstance(tmpl, np.generic):
        return stored.array[()]
    return stored.array


def load_checkpoint(
    path: str | os.PathLike, templates: Mapping[str, Any] | None = None
) -> tuple[dict[str, Any], dict]:
    """Load a checkpoint written by `save_checkpoint`.

    Returns `(groups, metadata)`.  Without `templates` each group is a flat
    `{path: np.ndarray}` dict (typed PRNG keys come back as their raw
    `uint32` key data).  With `templates` (group name -> pytree; leaves
    may be arrays, `jax.ShapeDtypeStruct`s or python scalars) every templated
    group is rebuilt into the template's structure, with dtype/shape checked
    leaf by leaf; array leaves come back as numpy arrays, python-scalar leaves
    as the same python type, typed PRNG keys as typed JAX key arrays.  Groups
    in the file but not in `templates` are returned flat.
    """
    import jax

    path = Path(path)
    stored_groups, metadata = _read_leaves(path)
    if templates is None:
        return {g: {p: leaf.array for p, leaf in leaves.items()} for g, leaves in stored_groups.items()}, metadata

    out: dict[str, Any] = {}
    for gname, tmpl_tree in templates.items():
        if gname not in stored_groups:
            raise _err(path, f"group {gname!r} missing from checkpoint (has {sorted(stored_groups)})")
        stored = stored_groups[gname]
        flat, treedef = _flatten(tmpl_tree)
        tmpl_paths = {p for p, _ in flat}
        extra = sorted(set(stored) - tmpl_paths)
        if extra:
            raise _err(path, f"leaf {gname}:{extra[0]!r} in checkpoint is not in the template ({len(extra)} unexpected)")
        leaves = []
        for p, tmpl in flat:
            if p not in stored:
                raise _err(path, f"leaf {gname}:{p!r} missing from checkpoint")
            leaves.append(_restore_leaf(path, gname, p, tmpl, stored[p]))
        out[gname] = jax.tree_util.tree_unflatten(treedef, leaves)
    for gname, leaves_ in stored_groups.items():
        if gname not in out:
            out[gname] = {p: leaf.array for p, leaf in leaves_.items()}
    return out, metadata


# ---------------------------------------------------------------------------
# manager
# ---------------------------------------------------------------------------

_CKPT_RE = re.compile(r"^ckpt-(\d{8,})(?:-r(\d+))?\.parquet$")


def skipped_warnings(errors: Iterable[CheckpointError]) -> list[str]:
    """One warning line per checkpoint passed over."""
    return [" ".join(f"skipping unusable checkpoint {e.path}: {e.reason}".split()) for e in errors]


class LoadedCheckpoint(NamedTuple):
    path: Path
    counter: int
    groups: dict[str, Any]
    metadata: dict


class CheckpointManager:
    """Rotating checkpoints in `RUN_DIR/checkpoints/ckpt-{counter:08d}.parquet`.

    `save` writes atomically, then prunes to the newest `keep` files plus
    the best-scoring one (`mode="max"`: higher score is better).  Files whose
    metadata cannot be read are never deleted (nor counted towards `keep`);
    `latest_valid` never deletes or renames anything either.
    """

    def __init__(self, run_dir: str | os.PathLike, keep: int, mode: str = "max") -> None:
        if keep < 1:
            raise ValueError(f"keep must be >= 1, got {keep}")
        if mode not in ("max", "min"):
            raise ValueError(f"mode must be 'max' or 'min', got {mode!r}")
        self.run_dir = Path(run_dir)
        self.dir = self.run_dir / "checkpoints"
        self.keep = int(keep)
        self.mode = mode
        self.dir.mkdir(parents=True, exist_ok=True)

    # -- paths ---------------------------------------------------------------
    def path_for(self, counter: int) -> Path:
        """Where checkpoint `counter` goes. If a file of that counter exists but cannot be read (a corrupt file a
        resumed run is about to pass again), the new one gets a `-rN` suffix: bad files are never overwritten."""
        path = self.dir / f"ckpt-{int(counter):08d}.parquet"
        retry = 0
        while path.exists() and not self._score_of(path)[0]:
            retry += 1
            path = self.dir / f"ckpt-{int(counter):08d}-r{retry}.parquet"
        return path

    @staticmethod
    def counter_of(path: str | os.PathLike) -> int:
        m = _CKPT_RE.match(Path(path).name)
        if not m:
            raise ValueError(f"not a checkpoint file name: {path}")
        return int(m.group(1))

    def list(self) -> list[Path]:
        """Checkpoint files sorted oldest -> newest (by counter); temp files ignored."""
        if not self.dir.is_dir():
            return []
        found = [
            ((int(m.group(1)), int(m.group(2) or 0)), p)
            for p in self.dir.iterdir()
            if (m := _CKPT_RE.match(p.name)) and p.is_file()
        ]
        return [p for _, p in sorted(found)]

    # -- save / prune --------------------------------------------------------
    def save(
        self,
        counter: int,
        groups: Mapping[str, Any],
        metadata: Mapping[str, Any],
        score: float | None = None,
    ) -> Path:
        counter = int(counter)
        if counter < 0:
            raise ValueError(f"counter must be >= 0, got {counter}")
        if score is not None:
            score = float(score)
        meta = dict(metadata)
        meta[MANAGER_KEY] = {"counter": counter, "score": score}
        path = save_checkpoint(self.path_for(counter), groups, meta)
        self.prune(protect=path)
        return path

    def _score_of(self, path: Path) -> tuple[bool, float | None]:
        """(readable, score)."""
        try:
            info = read_metadata(path).get(MANAGER_KEY) or {}
        except CheckpointError:
            return False, None
        s = info.get("score") if isinstance(info, dict) else None
        if isinstance(s, (int, float)) and not isinstance(s, bool) and not math.isnan(s):
            return True, float(s)
        return True, None

    def best(self) -> Path | None:
        """Path of the best-scoring readable checkpoint (ties -> newest), or None."""
        best_key, best_path = None, None
        for p in self.list():
            ok, s = self._score_of(p)
            if not ok or s is None:
                continue
            key = (s if self.mode == "max" else -s, self.counter_of(p))
            if best_key is None or key > best_key:
                best_key, best_path = key, p
        return best_path

    def prune(self, protect: Path | None = None) -> list[Path]:
        """Delete readable checkpoints outside (newest `keep`) + best. Returns deleted paths."""
        readable: list[Path] = []
        best_key, best_path = None, None
        for p in self.list():
            ok, s = self._score_of(p)
            if not ok:
                continue  # never delete what we cannot read
            readable.append(p)
            if s is not None:
                key = (s if self.mode == "max" else -s, self.counter_of(p))
                if best_key is None or key > best_key:
                    best_key, best_path = key, p
        keep = set(readable[-self.keep :])
        if best_path is not None:
            keep.add(best_path)
        if protect is not None:
            keep.add(Path(protect))
        deleted = []
        for p in readable:
            if p not in keep:
                try:
                    p.unlink()
                    deleted.append(p)
                except FileNotFoundError:
                    pass
                except OSError as e:  # an old file kept is no harm: the new checkpoint is written
                    log.warning("could not remove old checkpoint %s: %s", p, _describe_os_error(e))
        if deleted:
            _fsync_dir(self.dir)
        return deleted

    # -- load ----------------------------------------------------------------
    def latest_valid(
        self, templates: Mapping[str, Any] | None = None
    ) -> tuple[LoadedCheckpoint | None, list[str]]:
        """Newest checkpoint that loads, plus one warning line per skipped bad file.

        Returns `(LoadedCheckpoint | None, warnings)`.  Nothing is deleted or
        renamed.
        """
        loaded, errors = self.scan(templates)
        warnings = skipped_warnings(errors)
        for msg in warnings:
            log.warning(msg)
        return loaded, warnings

    def scan(
        self, templates: Mapping[str, Any] | None = None
    ) -> tuple[LoadedCheckpoint | None, list[CheckpointError]]:
        """Newest checkpoint that loads, and the error of each newer one that does not (newest first)."""
        errors: list[CheckpointError] = []
        for p in reversed(self.list()):
            try:
                groups, metadata = load_checkpoint(p, templates)
            except CheckpointError as e:
                errors.append(e)
                continue
            return LoadedCheckpoint(p, self.counter_of(p), groups, metadata), errors
        return None, errors
