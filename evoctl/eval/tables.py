"""The report's tables: evaluated runs grouped into the rows of Tables 3-5, their normalised scores, and Markdown.

Runs are grouped by (env, Kp, method, variant, ablations): a training ablation of appendix J (beta_NN by PPO, rho by
PGPE, a J.3 budget) is a row of its own after the plain method's. A group pools the returns of all its training
seeds x episodes.
The direct-torque methods and `random` do not use Kp, so they form one group per environment that appears in the
table of every Kp (as in Table 5).

Normalised score R (section 5, appendix H): per environment, 0 = the `random` method's mean return and 100 = the
mean return of the best non-EvoControl baseline (every method other than `evocontrol` and `random`; runs of a
training ablation are never a reference point). Every return
is normalised, then the group's mean and 95 % CI (`ci95`) are taken over the pooled normalised returns. The
reference points are taken over the whole environment, all Kp settings together: in Table 5 only one Kp column
reaches 100 and the torque baselines score the same in every column (`per_kp=True` normalises each Kp alone).
Without a `random` run or a baseline run in an environment the tables give raw mean returns and say so.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from evoctl.config import (ABLATION_LABELS, ENV_LABELS, METHOD_LABELS, METHODS, VARIANT_LABELS, VARIANTS, ControlConfig,
                           ablations)
from evoctl.control.methods import METHOD_LAWS
from evoctl.eval.cache import RunEval
from evoctl.eval.stats import ci95, distinct_evaluations, normalized_score

# Baseline rows in the order of Tables 3-5, EvoControl's variants after them. The tables list Random right after
# the PD laws, before the direct-torque methods, unlike config.METHODS.
BASELINE_ORDER = ("pd_position", "pd_delta", "pd_velocity", "pd_int_velocity", "random", "torque_hf", "torque_lf")
assert set(BASELINE_ORDER) == set(METHODS) - {"evocontrol"}
VARIANT_ORDER = VARIANTS
KP_FREE = tuple(m for m, law in METHOD_LAWS.items() if law == "torque")  # methods whose low-level law ignores Kp
NOT_BASELINES = ("evocontrol", "random")  # never the 100 point of the normalised score


# --- formatting ---------------------------------------------------------------------------------------------------
def _kp_key(kp) -> float | tuple[float, ...]:
    """A hashable Kp; a per-joint list of equal gains is the same setting as the one gain."""
    if isinstance(kp, (list, tuple)):
        vals = tuple(float(x) for x in kp)
        return vals[0] if len(set(vals)) == 1 else vals
    return float(kp)


def kp_text(kp) -> str:
    if kp is None:
        return "any"
    if isinstance(kp, tuple):
        return "[" + ", ".join(f"{x:g}" for x in kp) + "]"
    return f"{kp:g}"


def kp_slug(kp) -> str:
    """Kp as a part of a file name."""
    return "kp" + (kp_text(kp).strip("[]").replace(", ", "-") if kp is not None else "any")


def fmt(x: float | None, digits: int = 3) -> str:
    if x is None or not np.isfinite(x):
        return "n/a"
    if x == 0:
        return "0"
    if abs(x) >= 10**digits:
        return f"{x:.0f}"  # no scientific notation for large scores / returns
    return f"{x:.{digits}g}"


def _pm(mean: float | None, ci: float | None, digits: int = 3) -> str:
    if mean is None:
        return "n/a"
    return f"{fmt(mean, digits)} ± {fmt(ci, digits)}"


def method_label(method: str, variant: str | None, cfg=None, ablated: tuple[str, ...] = ()) -> str:
    """A row's label in the paper's words; the direct-torque labels name their control rate, and a training ablation
    (`ablated`: `config.ablations`) follows after a comma: `EvoControl (Full State), beta by PPO (J.1)`."""
    if method == "evocontrol":
        label = f"{METHOD_LABELS[method]} ({VARIANT_LABELS.get(variant, variant)})"
    elif method in ("torque_hf", "torque_lf"):
        control = cfg.control if cfg is not None else ControlConfig()
        hz = float(control.hz) if method == "torque_hf" else float(control.hz) / int(control.G)
        label = f"{METHOD_LABELS[method]} ({hz:g}Hz)"
    else:
        label = METHOD_LABELS.get(method, method)
    names = {f"{k}={v}": text for (k, v), text in ABLATION_LABELS.items()}
    return ", ".join([label, *(names[a] for a in ablated)])


def table_title(t: dict) -> str:
    title = f"{ENV_LABELS.get(t['env'], t['env'])} (`{t['env']}`)"
    if t["kp"] is not None:
        title += f", K_p = {kp_text(t['kp'])}"
    return title


# --- groups -------------------------------------------------------------------------------------------------------
def group_key(cfg) -> tuple:
    """(env, kp, method, variant, ablations); kp is None for the methods that ignore it, variant None outside
    evocontrol, ablations the training ablations the run is (`config.ablations`; empty for the paper's method)."""
    kp = None if cfg.method in KP_FREE else _kp_key(cfg.control.kp)
    variant = cfg.variant if cfg.method == "evocontrol" else None
    return (cfg.env, kp, cfg.method, variant, ablations(cfg))


def _config_signature(cfg) -> str:
    """Everything but the training seed and the bookkeeping sections: runs of one group should agree on it."""
    d = cfg.model_dump(mode="json")
    for k in ("seed", "service", "checkpoint", "eval"):
        d.pop(k, None)
    if d.get("method") != "evocontrol":
        d.pop("variant", None)
        d.pop("es", None)
    if d.get("method") in KP_FREE:
        d.get("control", {}).pop("kp", None)
        d.get("control", {}).pop("kd", None)
        d.get("control", {}).pop("damping_ratio", None)
    return json.dumps(d, sort_keys=True)


@dataclass
class Group:
    env: str
    kp: Any
    method: str
    variant: str | None
    ablations: tuple[str, ...] = ()  # config.ablations: the training ablations of its runs
    runs: list[RunEval] = field(default_factory=list)

    @property
    def key(self) -> tuple:
        return (self.env, self.kp, self.method, self.variant, self.ablations)

    @property
    def label(self) -> str:
        return method_label(self.method, self.variant, self.runs[0].cfg if self.runs else None, self.ablations)

    @property
    def returns(self) -> np.ndarray:
        """Every run's returns pooled, a run whose returns repeat another's once (`distinct_evaluations`)."""
        return np.concatenate(distinct_evaluations([r.returns for r in self.runs])) if self.runs else np.zeros((0,))

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns))

    @property
    def slug(self) -> str:
        return "_".join([self.method + (f"_{self.variant}" if self.variant else ""),
                         *(a.replace("=", "-") for a in self.ablations)])

    @property
    def seeds(self) -> list[int]:
        return sorted({int(r.cfg.seed) for r in self.runs})


def group_runs(evals: list[RunEval]) -> tuple[dict[tuple, Group], list[str]]:
    """The groups of `evals` by `group_key`, runs by training seed; and a note for each group whose runs differ in
    more than the seed or were evaluated on different episodes."""
    groups: dict[tuple, Group] = {}
    notes: list[str] = []
    for e in evals:
        k = group_key(e.cfg)
        groups.setdefault(k, Group(*k)).runs.append(e)
    for g in groups.values():
        g.runs.sort(key=lambda r: (int(r.cfg.seed), str(r.run_dir)))
        if len({_config_signature(r.cfg) for r in g.runs}) > 1:
            notes.append(f"{g.label} ({g.env}, K_p {kp_text(g.kp)}): its runs differ in more than the training seed "
                         f"({', '.join(str(r.run_dir) for r in g.runs)})")
        if len({(r.episodes, r.eval_seed) for r in g.runs}) > 1:
            notes.append(f"{g.label} ({g.env}): runs evaluated on different episode sets")
    return groups, notes


# --- normalised scores and rows -----------------------------------------------------------------------------------
def normalize_returns(returns, random_return: float, best_return: float) -> np.ndarray:
    return np.asarray([normalized_score(float(r), random_return, best_return) for r in np.asarray(returns)],
                      np.float64)


def references(groups: list[Group]) -> dict:
    """The 0 and 100 points of the normalised score over `groups` (those of one environment)."""
    paper = [g for g in groups if not g.ablations]  # the paper's methods set the scale; ablations are scored on it
    random = [g for g in paper if g.method == "random"]
    baselines = [g for g in paper if g.method not in NOT_BASELINES]
    ref: dict[str, Any] = {"normalized": bool(random and baselines)}
    if random:
        ref["random_return"] = float(np.mean(np.concatenate([g.returns for g in random])))
    if baselines:
        best = max(baselines, key=lambda g: g.mean_return)
        ref["best_baseline"] = {"method": best.method, "label": best.label, "kp": best.kp,
                                "mean_return": best.mean_return}
    if not random:
        ref["reason"] = "no `random` run"
    elif not baselines:
        ref["reason"] = "no non-EvoControl baseline run"
    return ref


def group_row(g: Group, ref: dict) -> dict:
    """One table row as report.json holds it; R and R_ci95 are None when the table is not normalised."""
    rets = g.returns
    row = {
        "label": g.label,
        "method": g.method,
        "variant": g.variant,
        "ablations": list(g.ablations),
        "kp": g.kp if not isinstance(g.kp, tuple) else list(g.kp),
        "seeds": len(g.runs),
        "training_seeds": g.seeds,
        "episodes": int(rets.size),
        "mean_return": float(np.mean(rets)),
        "ci95": ci95(rets),
        "R": None,
        "R_ci95": None,
        "run_dirs": [str(r.run_dir) for r in g.runs],
        "checkpoints": [r.checkpoint for r in g.runs],
        "unfinished_runs": [str(r.run_dir) for r in g.runs if not r.finished],
    }
    if ref["normalized"]:
        lo, hi = ref["random_return"], ref["best_baseline"]["mean_return"]
        norm = normalize_returns(rets, lo, hi)
        # the score is affine in the return: the mean of the normalised returns is the normalised mean, computed
        # from the mean so that the two reference groups score exactly 0 and 100
        row["R"] = float(normalized_score(row["mean_return"], lo, hi))
        row["R_ci95"] = ci95(norm)
    return row


# --- tables -------------------------------------------------------------------------------------------------------
def _row_order(method: str, variant: str | None) -> tuple:
    if method == "evocontrol":
        v = VARIANT_ORDER.index(variant) if variant in VARIANT_ORDER else len(VARIANT_ORDER)
        return (len(BASELINE_ORDER), v, str(variant))
    m = BASELINE_ORDER.index(method) if method in BASELINE_ORDER else len(BASELINE_ORDER) - 0.5
    return (m, 0, method)


def _ablation_order(ablated: tuple[str, ...]) -> tuple[int, ...]:
    """A method's plain row first, then its ablations in `config.ABLATION_LABELS`' order."""
    order = [f"{k}={v}" for k, v in ABLATION_LABELS]
    return tuple(order.index(a) for a in ablated)


def _kp_sort(kp) -> tuple:
    if kp is None:
        return (1, ())
    return (0, kp if isinstance(kp, tuple) else (kp,))


def build_tables(groups: dict[tuple, Group], per_kp: bool) -> list[dict]:
    """One table per (env, Kp): its groups in Table 3-5 order and the normalisation it uses."""
    tables = []
    for env in sorted({g.env for g in groups.values()}):
        env_groups = [g for g in groups.values() if g.env == env]
        kps = sorted({g.kp for g in env_groups if g.kp is not None}, key=_kp_sort) or [None]
        for kp in kps:
            members = [g for g in env_groups if g.kp == kp or g.kp is None]
            members.sort(key=lambda g: (*_row_order(g.method, g.variant), _ablation_order(g.ablations)))
            ref = references(members if per_kp else env_groups)
            tables.append({"env": env, "kp": kp, "several_kp": len(kps) > 1, "groups": members, "ref": ref})
    return tables


def table_markdown(t: dict, rows: list[dict], per_kp: bool) -> str:
    """One table's section of report.md: its heading, what R means there, and the rows."""
    ref = t["ref"]
    lines = [f"## {table_title(t)}" + ("" if ref["normalized"] else " — raw mean returns (not normalised)"), ""]
    if ref["normalized"]:
        b = ref["best_baseline"]
        where = "this K_p" if per_kp else "this environment"
        best_kp = f", K_p = {kp_text(b['kp'])}" if b["kp"] is not None and (t["several_kp"] or per_kp) else ""
        lines.append(
            f"R: normalised return over {where}: 0 = {METHOD_LABELS['random']} (mean return "
            f"{fmt(ref['random_return'], 4)}), 100 = best non-EvoControl baseline, {b['label']}{best_kp} "
            f"(mean return {fmt(b['mean_return'], 4)}). ± = 95 % CI over training seeds x evaluation episodes."
        )
        r_head = "R ↑"
    else:
        lines.append(f"Not normalised ({ref['reason']} in this environment): the R column is empty; compare the "
                     "mean returns. ± = 95 % CI over training seeds x evaluation episodes.")
        r_head = f"R ↑ (n/a: {ref['reason']})"
    lines += [
        "",
        f"| Same PPO high-level alg. ρ with a low-level policy β of | {r_head} | mean return | seeds | episodes |",
        "|---|---:|---:|---:|---:|",
    ]
    for row in rows:
        unfinished = " (unfinished)" if row["unfinished_runs"] else ""
        lines.append(f"| {row['label']}{unfinished} | {_pm(row['R'], row['R_ci95'])} | "
                     f"{fmt(row['mean_return'], 4)} ± {fmt(row['ci95'])} | {row['seeds']} | {row['episodes']} |")
    return "\n".join(lines) + "\n"
