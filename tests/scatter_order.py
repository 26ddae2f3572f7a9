"""Does any floating-point scatter-add in a program depend on the order of its updates?

On a GPU, XLA runs a scatter-add whose indices it cannot prove unique as one atomic add per update, in whatever
order the threads get there. The result is the same bits every run only if no element's sum depends on that
order: each element gets at most one update, or two onto an exact zero ((0 + a) + b == (0 + b) + a in IEEE
arithmetic). Three updates or more, or two onto a non-zero value, can round differently from run to run. Integer
adds are exact in any order.

`scatter_adds(fn, *args)` reads the program's jaxpr and folds everything that depends on constants alone (MJX's
scatter indices come from the model: body tree, DoF addresses), so for each scatter-add it knows the indices and
whether it starts from zeros, without running the program. One record per scatter-add met (inside scans, conds
and nested jits too).
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
from jax._src import source_info_util
from jax.extend import core


@dataclasses.dataclass
class ScatterAdd:
    where: str  # the jaxpr's source line for it
    dtype: str
    indices_known: bool  # False: they depend on the program's inputs (data-dependent)
    max_updates: int = 0  # the most updates any one element gets
    collides_onto_nonzero: bool = False  # some element gets two updates or more and may not start at zero

    @property
    def order_independent(self) -> bool:
        if not np.issubdtype(np.dtype(self.dtype), np.floating):
            return True
        if not self.indices_known:
            return False
        return self.max_updates <= 1 or (self.max_updates == 2 and not self.collides_onto_nonzero)


_UNKNOWN = object()


class _Deferred:
    """A value that constants determine, computed only if a scatter-add needs it: most of what MJX derives from the
    model never reaches an index, and evaluating it op by op compiles hundreds of one-op programs."""

    def __init__(self, eqn, ins):
        self.eqn, self.ins, self.value = eqn, ins, None

    def get(self, index):
        if self.value is None:
            eqn = self.eqn
            out = eqn.primitive.bind(*[_force(x) for x in self.ins], **eqn.params)
            self.value = out if eqn.primitive.multiple_results else [out]
            self.ins = None
        return self.value[index]


class _Output:
    def __init__(self, deferred, index):
        self.deferred, self.index = deferred, index


def _force(x):
    return x.deferred.get(x.index) if isinstance(x, _Output) else x


def _split(sub) -> tuple[core.Jaxpr, list]:
    return (sub.jaxpr, list(sub.consts)) if isinstance(sub, core.ClosedJaxpr) else (sub, [])


def _where(eqn) -> str:
    frame = source_info_util.user_frame(eqn.source_info.traceback)
    return f"{frame.file_name.split('site-packages/')[-1]}:{frame.start_line}" if frame else str(eqn.primitive)


def _updates_per_element(operand_shape, indices, updates_shape, params) -> np.ndarray:
    """The same scatter-add, of ones onto zeros: exact for windows and vmap's batching dimensions alike."""
    counts = jax.lax.scatter_add(np.zeros(operand_shape, np.int32), indices, np.ones(updates_shape, np.int32),
                                 params["dimension_numbers"], mode=params["mode"])
    return np.asarray(counts)


def _sub_jaxprs(eqn):
    """Every jaxpr in the equation's parameters, whatever the primitive (as `jax.extend.core.jaxprs_in_params`,
    but keeping a closed jaxpr's consts)."""
    for value in eqn.params.values():
        for v in value if isinstance(value, tuple) else (value,):
            if isinstance(v, (core.Jaxpr, core.ClosedJaxpr)):
                yield v


def _walk(jaxpr: core.Jaxpr, consts: list, values: list, out: list[ScatterAdd]) -> list:
    """Fold what `consts` (and the known `values`) determine, recording each scatter-add; returns the outputs."""
    env = dict(zip(jaxpr.constvars, consts))

    def read(v):
        if isinstance(v, core.Literal):
            return v.val
        return env.get(v, _UNKNOWN)

    for var, val in zip(jaxpr.invars, values):
        env[var] = val
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        known = all(x is not _UNKNOWN for x in ins)
        if eqn.primitive.name == "scatter-add":
            operand, indices = _force(ins[0]), _force(ins[1])
            rec = ScatterAdd(_where(eqn), str(eqn.invars[0].aval.dtype), indices is not _UNKNOWN)
            if rec.indices_known:
                counts = _updates_per_element(eqn.invars[0].aval.shape, indices, eqn.invars[2].aval.shape, eqn.params)
                rec.max_updates = int(counts.max(initial=0))
                shared = counts >= 2
                if operand is _UNKNOWN:
                    rec.collides_onto_nonzero = bool(shared.any())
                else:
                    rec.collides_onto_nonzero = bool(np.any(shared & (np.asarray(operand) != 0)))
            out.append(rec)
        subs = list(_sub_jaxprs(eqn))
        results = [_UNKNOWN] * len(eqn.outvars)
        if eqn.primitive.name == "scan":  # its consts known, carries and xs not: every iteration's scatters alike
            n = eqn.params["num_consts"]
            _walk(*_split(subs[0]), ins[:n] + [_UNKNOWN] * (len(ins) - n), out)
        elif eqn.primitive.name == "cond":
            for branch in subs:
                _walk(*_split(branch), ins[1:], out)
        elif len(subs) == 1 and len(_split(subs[0])[0].invars) == len(ins):  # jit, custom_jvp/vjp, remat: a call
            results = _walk(*_split(subs[0]), ins, out)
        elif subs:  # while loops and anything else: look inside, assume nothing about its inputs
            for sub in subs:
                jx, consts = _split(sub)
                _walk(jx, consts, [_UNKNOWN] * len(jx.invars), out)
        elif known and not eqn.effects:
            deferred = _Deferred(eqn, ins)
            results = [_Output(deferred, i) for i in range(len(eqn.outvars))]
        for var, val in zip(eqn.outvars, results):
            env[var] = val
    return [read(v) for v in jaxpr.outvars]


def scatter_adds(fn, *args) -> list[ScatterAdd]:
    closed = jax.make_jaxpr(fn)(*args)
    out: list[ScatterAdd] = []
    _walk(closed.jaxpr, closed.consts, [_UNKNOWN] * len(closed.jaxpr.invars), out)
    return out
