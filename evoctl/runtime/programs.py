"""Lowered programs on disk, so that a warm start skips tracing: each compiled unit's StableHLO, exported with
`jax.export`, next to JAX's persistent compilation cache.

JAX's persistent cache keeps the compiled executables, but finding one needs the lowered program, and lowering means
tracing the Python again: for the ES evaluation that is seconds of single-threaded Python in every process (the
CLI, each Ray worker) before a cached executable can be found. An exported program is data (a flatbuffer holding
MLIR bytecode; loading it runs no Python code from the file) and it is the program that runs, cold or warm: a unit
exported in one process and loaded in the next compiles to the same executable.

A program is stored under a key of everything it is a function of: the unit's name, the config, evoctl's own
source files and assets, the versions of the libraries that trace into it, the backend and the JAX options that
change tracing. A changed key is simply another file; nothing is ever looked up by a partial key.

Each unit is exported as a function of flat arrays to flat arrays (custom pytree nodes, such as MJX's, cannot be
serialised); the output's structure is stored beside it as JSON, with subtrees that have the structure of an
argument (a training state in, a training state out) or of the run's state recorded as references to them.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import logging
import os
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Callable

import jax

FORMAT = 1
SUBDIR = "evoctl-programs"  # inside JAX's cache directory: a fresh JAX cache is a fresh program cache too
# Distributions whose code is traced into a unit (a new version may lower differently).
_TRACED = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax", "evosax", "numpy", "ml_dtypes")


class NotExportable(Exception):
    """This unit cannot be stored: its output structure cannot be described, or jax cannot serialise its program
    (a host callback). It falls back to plain jit."""


@lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """evoctl's sources and assets, the traced libraries' versions, the backend and tracing options."""
    h = hashlib.sha256(f"format {FORMAT}".encode())
    root = Path(__file__).resolve().parents[1]
    for path in sorted(p for p in root.rglob("*") if p.suffix in (".py", ".xml") and p.is_file()):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    for name in _TRACED:
        try:
            h.update(f"{name}=={metadata.version(name)}".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{name} absent".encode())
    options = (jax.default_backend(), jax.config.jax_enable_x64, jax.config.jax_default_matmul_precision)
    h.update(repr(options).encode())
    return h.hexdigest()


# --- output structure, described relative to the arguments ---------------------------------------------------
def describe(treedef, arg_treedefs: list, state_treedef: Callable | None):
    """JSON for `treedef`: plain containers spelled out, leaves as "leaf", and any subtree with the structure of
    argument i as {"arg": i}, or of the run's state as {"state": true}. Raises NotExportable otherwise."""
    for i, t in enumerate(arg_treedefs):
        if treedef == t and treedef.num_leaves > 1:
            return {"arg": i}
    node = treedef.node_data()
    if node is None:
        return "leaf"
    kind, aux = node
    children = treedef.children()
    if kind is type(None):
        return None
    if kind in (tuple, list):
        return {kind.__name__: [describe(c, arg_treedefs, state_treedef) for c in children]}
    if kind is dict and all(isinstance(k, str) for k in aux):
        return {"dict": {k: describe(c, arg_treedefs, state_treedef) for k, c in zip(aux, children)}}
    if state_treedef is not None and treedef == state_treedef():
        return {"state": True}
    raise NotExportable(f"cannot describe a {kind.__name__} output")


def rebuild(desc, arg_treedefs: list, state_treedef: Callable | None):
    """The treedef `describe` described, given the arguments' treedefs of this call."""

    def example(d):
        if d == "leaf":
            return 0
        if d is None:
            return None
        if "arg" in d:
            t = arg_treedefs[d["arg"]]
            return jax.tree_util.tree_unflatten(t, [0] * t.num_leaves)
        if "state" in d:
            t = state_treedef()
            return jax.tree_util.tree_unflatten(t, [0] * t.num_leaves)
        if "dict" in d:
            return {k: example(v) for k, v in d["dict"].items()}
        kind = tuple if "tuple" in d else list
        return kind(example(v) for v in d[kind.__name__])

    return jax.tree_util.tree_structure(example(desc))


# --- the store ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Program:
    exported: jax.export.Exported  # flat arrays -> flat arrays
    output: object  # `describe`'s JSON for the output structure


class ProgramCache:
    def __init__(self, directory: str | Path):
        self.dir = Path(directory)

    @classmethod
    def default(cls) -> "ProgramCache | None":
        """Beside JAX's persistent cache, when one is configured (the CLI configures it; EVOCTL_COMPILATION_CACHE=off
        turns both off); None otherwise."""
        cache = jax.config.jax_compilation_cache_dir
        if not cache or importlib.util.find_spec("flatbuffers") is None:  # jax.export's serialiser (a pinned dependency)
            return None
        return cls(Path(cache) / SUBDIR)

    def _paths(self, name: str, key: str) -> tuple[Path, Path]:
        digest = hashlib.sha256(f"{name}\0{key}\0{code_fingerprint()}".encode()).hexdigest()[:32]
        return self.dir / f"{name}-{digest}.exported", self.dir / f"{name}-{digest}.json"

    def load(self, name: str, key: str) -> Program | None:
        """The stored program, or None (absent, or unreadable: then it is exported again and overwritten)."""
        blob_path, meta_path = self._paths(name, key)
        try:
            meta = json.loads(meta_path.read_text())
            exported = jax.export.deserialize(bytearray(blob_path.read_bytes()))
        except Exception:  # noqa: BLE001 - absent, or damaged (a flatbuffer fails in many ways): it is only a cache
            return None
        if meta.get("format") != FORMAT or len(exported.in_avals) != meta.get("num_args"):
            return None
        return Program(exported, meta["output"])

    def store(self, name: str, key: str, program: Program) -> None:
        """Write atomically, the program first and its description last: a reader that finds the description finds the
        program (one missing or damaged is exported again). A cache that cannot be written (read-only, full) costs
        only the next process's tracing: it is logged, not raised."""
        try:
            self._store(name, key, program)
        except OSError as err:
            logging.getLogger(__name__).warning("evoctl: could not store the %s program (%s)", name, err)

    def _store(self, name: str, key: str, program: Program) -> None:
        blob_path, meta_path = self._paths(name, key)
        self.dir.mkdir(parents=True, exist_ok=True)
        meta = {"format": FORMAT, "unit": name, "num_args": len(program.exported.in_avals), "output": program.output,
                "platforms": list(program.exported.platforms)}
        for path, data in ((blob_path, bytes(program.exported.serialize())), (meta_path, json.dumps(meta).encode())):
            fd, tmp = tempfile.mkstemp(dir=self.dir, prefix=".tmp-")
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)


def export_flat(jitted, args: tuple, state_treedef: Callable | None) -> Program:
    """Export `jitted` at `args` (arrays or ShapeDtypeStructs) as a function of the flat argument leaves."""
    leaves, in_tree = jax.tree_util.tree_flatten(args)
    arg_treedefs = [jax.tree_util.tree_structure(a) for a in args]
    out_tree = []

    def flat(*flat_args):
        out = jitted(*jax.tree_util.tree_unflatten(in_tree, flat_args))
        out_leaves, tree = jax.tree_util.tree_flatten(out)
        out_tree.append(tree)
        return out_leaves

    try:
        exported = jax.export.export(jax.jit(flat))(*leaves)
    except NotImplementedError as err:  # a program jax cannot serialise (a host callback: jax.debug.print, say)
        raise NotExportable(str(err)) from None
    return Program(exported, describe(out_tree[0], arg_treedefs, state_treedef))
