"""The paper's Tables 3-5 from `benchmarks/reproduce.py`'s result rows (its jsonl files), beside the paper's values.

A row is one training run (one cell, one seed) and its evaluation returns (128 episodes at the paper's protocol);
its `name` is the cell and the seed: `t3-ENV-ROW-sSEED`, `t4-safety_reacher-ROW-sSEED`,
`t5-reacher1d-kpKP[-kdtuned]-ROW-sSEED`, ROW as in `paper.ROWS` (`pd_position`, `evocontrol-full_state`, ...). A
cell pools every row of its name, whatever the device. Table 5's `kdtuned` cells keep the tuned Kd at every Kp (the
paper's definition); cells without the tag derived Kd from Kp (Kd ∝ √Kp, `control.pd.derive_kd`) and are extra rows.
The methods whose law ignores the PD gains (direct torque, random) are one cell per table whatever Kp their name
gives, shown in every Kp column as in the paper.

Per cell: the paper's pooled mean ± 95 % CI over all episodes of all seeds, a CI across seeds
(`stats.seed_bootstrap_ci`), the normalised score R, seeds, episodes and the mean training wall time per device.
R is the paper's (section 5, appendix H): per table and environment, 0 = the Random cell's pooled mean return,
100 = the best pooled mean of a non-EvoControl cell of the paper's definition; a table spans all its Kp columns
(Table 5: the paper's PD Position at Kp = 10 is its only 100). R ± CI is the pooled mean and CI of the normalised
returns; the across-seed interval is normalised at its ends. EvoControl rows are evaluated with the last section's
blend (α = 1/K, the row's `alpha`) and, in an "α = 0" row, with β_NN alone (a row's `alpha_zero`, or the row itself
when it was evaluated with `final_alpha` = zero).
"""

from __future__ import annotations

import json
import re
import textwrap
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from evoctl.config import ENV_LABELS, VARIANT_LABELS
from evoctl.eval import paper
from evoctl.eval.stats import BOOTSTRAP_RESAMPLES, ci95, distinct_evaluations, normalized_score, seed_bootstrap_ci
from evoctl.eval.tables import KP_FREE, fmt, method_label

PAPER_KD = "kdtuned"  # Table 5's tag for the paper's definition (tuned Kd at every Kp)
KD_LABELS = {None: "K_d ∝ √K_p"}  # Table 5's other Kd rules, as extra rows
TABLES = ("3", "4", "5")
TABLE_TITLES = {
    "3": "Table 3: the Brax suite and Reacher 1D",
    "4": "Table 4: Safety Critical Reacher",
    "5": "Table 5: Reacher 1D, K_p sweep",
}
NOT_RUN = "not run"
_PREFIX = re.compile(r"^t(?P<table>[345])-(?P<env>[a-z0-9_]+)(?:-kp(?P<kp>.+?))?(?:-(?P<kd>kd[a-z0-9_]+))?$")
# Appendix J's cells (benchmarks/reproduce.py's plan_ablations): j1-ENV, j3-1-ENV-popP, j3-2-ENV-popP, j8a-ENV,
# j8b-ENV, j10-ENV-rho_random|rho_zero.
_ABLATION = re.compile(r"^(?:(?P<j1>j1)|(?P<j3>j3-[12])|j8(?P<j8>[ab])|(?P<j10>j10))-(?P<env>[a-z0-9_]+)"
                       r"(?:-pop(?P<pop>\d+)|-(?P<rho>rho_[a-z]+))?$")
ABLATION_TABLES = ("j1", "j3-1", "j3-2", "j8", "j10")


class ResultsError(ValueError):
    """A result row that cannot be placed: its name and fields disagree, or a field is missing."""


# --- rows and cells -----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CellKey:
    table: str  # "3", "4" or "5"
    env: str
    row: str  # paper.ROWS' names
    kp: float | None = None  # Table 5's column; None in Tables 3-4 and for the Kp-free methods
    kd: str | None = None  # Table 5: PAPER_KD, None (Kd derived from Kp) or another tag
    col: str | None = None  # an ablation's column: J.3's `popP`, J.8's version `a`/`b`, J.10's `rho_random`/`rho_zero`

    @property
    def paper_definition(self) -> bool:
        return self.table != "5" or self.kp is None or self.kd == PAPER_KD


@dataclass(frozen=True)
class Run:
    """One row: a training run's evaluations. `returns` is the default evaluation (EvoControl: the last section's
    α), `zero` EvoControl's at α = 0; either may be missing."""

    name: str
    seed: int
    device: str
    train_wall_s: float | None
    seeds_together: int
    cells_at_once: int  # training runs sharing the machine while this one trained (reproduce.py --jobs)
    alpha: float | None
    returns: np.ndarray | None
    zero: np.ndarray | None
    curve: dict | None = None  # the periodic evaluation during training (`io.metrics.read_curve`'s keys), if any
    wall_device: str = ""  # where train_wall_s was spent: `device`, or "A + B" for a run continued on another one


@dataclass
class Cell:
    key: CellKey
    budget: str
    runs: list[Run] = field(default_factory=list)
    _stats: dict = field(default_factory=dict, repr=False)

    def evaluation(self, zero: bool) -> list[tuple[Run, np.ndarray]]:
        out = [(r, r.zero if zero else r.returns) for r in self.runs]
        return [(r, x) for r, x in out if x is not None]

    def stats(self, zero: bool) -> Stats | None:
        """`cell_stats` of the default evaluation or of α = 0, computed once."""
        if zero not in self._stats:
            self._stats[zero] = cell_stats(self.evaluation(zero))
        return self._stats[zero]


def row_slug(method: str, variant: str | None) -> str:
    return f"evocontrol-{variant}" if method == "evocontrol" else method


def _returns(values, what: str) -> np.ndarray:
    x = np.asarray(values, dtype=np.float64).ravel()
    if x.size == 0:
        raise ResultsError(f"{what}: no returns")
    return x


def parse_row(rec: dict) -> tuple[CellKey, str, Run]:
    """The cell, budget and run of one jsonl row."""
    name = rec.get("name", "?")
    try:
        method, seed, budget = rec["method"], int(rec["seed"]), rec["budget"]
        row = row_slug(method, rec.get("variant"))
        suffix = f"-{row}-s{seed}"
        if not name.endswith(suffix):
            raise ResultsError(f"{name}: the name does not end in {suffix!r} (its method, variant and seed)")
        m = _PREFIX.match(name[: -len(suffix)])
        a = None if m else _ABLATION.match(name[: -len(suffix)])
        if m is None and a is None:
            raise ResultsError(f"{name}: not a reproduce.py cell name (t3-ENV-..., t4-..., t5-ENV-kpKP-..., "
                               "j1-ENV-..., j3-1-ENV-popP-...)")
        table, env = (m["table"], m["env"]) if m else (_ablation_table(a), a["env"])
        if env != rec["env"]:
            raise ResultsError(f"{name}: env {rec['env']!r} in the row")
        kp = kd = None
        if a is not None:
            col = _ablation_col(a, name, rec, method)
            if table == "j10" and rec.get("rho", "trained") != col.removeprefix("rho_"):
                raise ResultsError(f"{name}: evaluated with rho {rec.get('rho', 'trained')!r}")
            return CellKey(table, env, row, col=col), budget, _run(rec, name, seed, method)
        if table == "5" and method not in KP_FREE:
            if m["kp"] is None:
                raise ResultsError(f"{name}: a Table 5 cell without its Kp")
            kp, kd = float(m["kp"]), m["kd"]
        run = _run(rec, name, seed, method)
    except KeyError as e:
        raise ResultsError(f"{name}: no {e.args[0]!r} field") from None
    except (TypeError, ValueError) as e:
        raise ResultsError(f"{name}: {e}") from None
    return CellKey(table, env, row, kp, kd), budget, run


def _run(rec: dict, name: str, seed: int, method: str) -> Run:
    """One row's evaluations (an EvoControl row's α = 0 one too, where it has it)."""
    zero_main = method == "evocontrol" and (rec.get("final_alpha") in ("zero", 0) or rec.get("alpha") == 0)
    main = _returns(rec["returns"], name)
    zero = main if zero_main else None
    if method == "evocontrol" and rec.get("alpha_zero") and zero is None:
        zero = _returns(rec["alpha_zero"]["returns"], f"{name} alpha_zero")
    device = str(rec.get("device", "unknown"))
    return Run(name=name, seed=seed, device=device,
              train_wall_s=float(rec["train_wall_s"]) if rec.get("train_wall_s") is not None else None,
              seeds_together=int(rec.get("seeds_together") or 1),
              cells_at_once=int(rec.get("cells_at_once") or 1),
              alpha=None if zero_main or rec.get("alpha") is None else float(rec["alpha"]),
              returns=None if zero_main else main, zero=zero, curve=_curve(rec.get("curve"), name),
              wall_device=" + ".join(sorted({str(a["device"]) for a in rec.get("attempts") or []})) or device)


def _curve(curve: dict | None, name: str) -> dict | None:
    """A row's learning curve as arrays, or None where it recorded none (an empty curve counts as none)."""
    if not curve or not curve.get("step"):
        return None
    keys = ("step", "rho_steps", "return_mean", "return_std", "episodes")
    if any(k not in curve for k in keys) or len({len(curve[k]) for k in keys}) != 1:
        raise ResultsError(f"{name}: a curve needs {', '.join(keys)} of one length")
    return {k: np.asarray(curve[k], np.int64 if k == "step" else np.float64) for k in keys}


def _ablation_table(a: re.Match) -> str:
    return "j1" if a["j1"] else a["j3"] or ("j8" if a["j8"] else "j10")


def _ablation_col(a: re.Match, name: str, rec: dict, method: str) -> str | None:
    table = _ablation_table(a)
    needs = {"j3-1": "pop", "j3-2": "pop", "j10": "rho"}.get(table)
    if needs and a[needs] is None:
        raise ResultsError(f"{name}: a {table} cell without its {'popP' if needs == 'pop' else 'rho_RHO'}")
    if table == "j1" and method != "evocontrol":
        raise ResultsError(f"{name}: J.1 trains EvoControl's beta_NN, not {method}")
    return f"pop{a['pop']}" if a["pop"] else a["rho"] or a["j8"]


def read_rows(paths: Iterable[Path]) -> list[dict]:
    rows = []
    for path in paths:
        for i, line in enumerate(Path(path).read_text().splitlines(), 1):
            if line.strip():
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError as e:
                    raise ResultsError(f"{path}:{i}: not JSON ({e.msg})") from None
    return rows


def build_cells(rows: Iterable[dict]) -> dict[tuple[str, CellKey], Cell]:
    """Every row in its (budget, cell), runs by seed then device."""
    cells: dict[tuple[str, CellKey], Cell] = {}
    for rec in rows:
        key, budget, run = parse_row(rec)
        cells.setdefault((budget, key), Cell(key, budget)).runs.append(run)
    for c in cells.values():
        c.runs.sort(key=lambda r: (r.seed, r.device, r.name))
    return cells


# --- statistics ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Stats:
    seeds: int  # distinct training seeds
    runs: int  # rows (a seed measured on two devices is two runs)
    episodes: int
    mean: float
    ci95: float
    seed_ci: tuple[float, float] | None  # None with a single distinct evaluation
    wall: dict[str, tuple[float, int, int]]  # device -> (mean train_wall_s, seeds trained together, runs at once)
    evaluations: int = 1  # distinct evaluations: runs whose returns are the same numbers count once


def cell_stats(evaluation: list[tuple[Run, np.ndarray]]) -> Stats | None:
    if not evaluation:
        return None
    runs = [r for r, _ in evaluation]
    distinct = distinct_evaluations([np.asarray(x) for _, x in evaluation])
    pooled = np.concatenate(distinct)
    wall: dict[str, tuple[float, int, int]] = {}
    for dev in sorted({r.wall_device for r in runs}):
        on = [r for r in runs if r.wall_device == dev]
        times = [r.train_wall_s for r in on if r.train_wall_s is not None]
        if times:
            wall[dev] = (float(np.mean(times)), max(r.seeds_together for r in on), max(r.cells_at_once for r in on))
    return Stats(seeds=len({r.seed for r in runs}), runs=len(runs), episodes=int(pooled.size),
                 mean=float(np.mean(pooled)), ci95=ci95(pooled),
                 seed_ci=seed_bootstrap_ci(distinct) if len(distinct) > 1 else None,
                 wall=wall, evaluations=len(distinct))


@dataclass(frozen=True)
class Reference:
    """The 0 and 100 points of R in one table and environment; `reason` says why there are none."""

    random_return: float | None = None
    best: CellKey | None = None
    best_return: float | None = None
    reason: str | None = None

    @property
    def normalized(self) -> bool:
        return self.reason is None

    def score(self, x: float) -> float:
        return normalized_score(x, self.random_return, self.best_return)

    def scale(self, ci: float) -> float:
        return 100.0 * ci / abs(self.best_return - self.random_return)


def reference(cells: list[Cell]) -> Reference:
    """R's reference points over the cells of one table and environment (the paper's definition only)."""
    own = [c for c in cells if c.key.paper_definition]
    rand = [s for c in own if c.key.row == "random" and (s := c.stats(False))]
    base = [(s.mean, c.key) for c in own if c.key.row != "random" and not c.key.row.startswith("evocontrol")
            and (s := c.stats(False))]
    if not rand:
        return Reference(reason="no Random cell")
    if not base:
        return Reference(reason="no non-EvoControl cell")
    best_return, best = max(base, key=lambda b: b[0])
    if best_return == rand[0].mean:
        return Reference(reason="the best non-EvoControl cell scores as Random")
    return Reference(rand[0].mean, best, best_return)


# --- layout -------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Line:
    """One row of a table section: a cell's evaluation (the cell may be absent: not run)."""

    key: CellKey
    zero: bool  # EvoControl at α = 0
    cell: Cell | None
    paper_r: str | None = None
    paper_return: str | None = None
    paper_minutes: str | None = None

    @property
    def label(self) -> str:
        row = self.key.row
        if row.startswith("evocontrol-"):
            variant = row.removeprefix("evocontrol-")
            text = method_label("evocontrol", variant) if variant in VARIANT_LABELS else f"EvoControl ({variant})"
        else:
            text = method_label(row, None)
        if self.zero:
            text += ", α = 0"
        if not self.key.paper_definition:
            text += f", {KD_LABELS.get(self.key.kd, self.key.kd)}"
        return text

    @property
    def stats(self) -> Stats | None:
        return self.cell.stats(self.zero) if self.cell else None


@dataclass
class Section:
    """One column of the paper's table (Table 3: an env; Table 5: a Kp) with its lines."""

    title: str
    env: str
    kp: float | None
    lines: list[Line]

    @property
    def measured(self) -> bool:
        return any(ln.cell is not None for ln in self.lines)


@dataclass
class Table:
    table: str
    budget: str
    sections: list[Section]
    refs: dict[str, Reference]  # env -> R's reference points

    @property
    def devices(self) -> list[str]:
        return sorted({r.device for s in self.sections for ln in s.lines if ln.cell for r in ln.cell.runs})


def _kp_col(kp: float) -> int | None:
    return paper.TABLE5_KP.index(kp) if kp in paper.TABLE5_KP else None


def _paper_values(table: str, env: str, kp: float | None, row: str) -> tuple[str | None, str | None, str | None]:
    if row not in paper.ROWS:
        return None, None, None
    if table == "3" and env in paper.TABLE3_ENVS:
        i = paper.TABLE3_ENVS.index(env)
        return paper.TABLE3_R[row][i], paper.TABLE24_RETURN[row][i], paper.TABLE25_MINUTES[row][i]
    if table == "4" and env == paper.TABLE4_ENV:
        return paper.TABLE4_R[row], None, None
    if table == "5" and env == paper.TABLE5_ENV and kp is not None and _kp_col(kp) is not None:
        return paper.TABLE5_R[row][_kp_col(kp)], None, None
    return None, None, None


def _lines(table: str, env: str, kp: float | None, cells: dict[CellKey, Cell]) -> list[Line]:
    """The paper's rows in its order (an α = 0 line after each EvoControl row that has runs), then the measured
    rows the paper does not have (another Kd rule, another method), in the same order."""
    def key_of(row: str, kd: str | None) -> CellKey:
        if table != "5" or row in KP_FREE:
            return CellKey(table, env, row)
        return CellKey(table, env, row, kp, kd)

    def with_zero(key: CellKey, paper_vals=(None, None, None)) -> list[Line]:
        cell = cells.get(key)
        out = [Line(key, False, cell, *paper_vals)]
        if key.row.startswith("evocontrol") and cell is not None:
            out.append(Line(key, True, cell))
        return out

    here = [k for k in cells if k.table == table and k.env == env and (k.kp == kp or k.kp is None)]
    rows = list(paper.ROWS) + sorted({k.row for k in here} - set(paper.ROWS))
    lines: list[Line] = []
    for row in rows:
        key = key_of(row, PAPER_KD)
        if row in paper.ROWS or key in cells:
            lines += with_zero(key, _paper_values(table, env, kp, row))
    extra_kd = sorted({k.kd for k in here if not k.paper_definition}, key=lambda kd: (kd is not None, kd or ""))
    for kd in extra_kd:
        for row in rows:
            if row not in KP_FREE and key_of(row, kd) in cells:
                lines += with_zero(key_of(row, kd))
    return lines


def build_table(table: str, budget: str, cells: dict[tuple[str, CellKey], Cell]) -> Table:
    own = {k: c for (b, k), c in cells.items() if b == budget and k.table == table}
    if table == "3":
        envs = list(paper.TABLE3_ENVS) + sorted({k.env for k in own} - set(paper.TABLE3_ENVS))
        sections = [Section(ENV_LABELS.get(e, e), e, None, _lines(table, e, None, own)) for e in envs]
    elif table == "4":
        envs = [paper.TABLE4_ENV] + sorted({k.env for k in own} - {paper.TABLE4_ENV})
        sections = [Section(ENV_LABELS.get(e, e), e, None, _lines(table, e, None, own)) for e in envs]
    else:
        envs = [paper.TABLE5_ENV] + sorted({k.env for k in own} - {paper.TABLE5_ENV})
        sections = []
        for e in envs:
            kps = sorted(set(paper.TABLE5_KP) | {k.kp for k in own if k.env == e and k.kp is not None})
            prefix = "" if e == paper.TABLE5_ENV else f"{ENV_LABELS.get(e, e)}, "
            sections += [Section(f"{prefix}K_p = {kp:g}", e, kp, _lines(table, e, kp, own)) for kp in kps]
    refs = {e: reference([c for k, c in own.items() if k.env == e]) for e in envs}
    return Table(table, budget, sections, refs)


@dataclass(frozen=True)
class CurveLine:
    """One row's learning curves in a figure: every seed's periodic evaluation, or (Random, which trains nothing)
    its evaluation's mean as a level line."""

    label: str
    curves: list[dict]
    level: float | None = None


def section_curves(section: Section) -> list[CurveLine]:
    """The learning curves (Figures 3-12) of a table section's measured rows, in the table's order; EvoControl's
    α = 0 lines are evaluations of the end of the same runs, so they add no curve."""
    out = []
    for ln in section.lines:
        if ln.cell is None or ln.zero:
            continue
        if ln.key.row == "random":
            if ln.stats is not None:
                out.append(CurveLine(ln.label, [], ln.stats.mean))
            continue
        curves = [r.curve for r in ln.cell.runs if r.curve is not None]
        if curves:
            out.append(CurveLine(ln.label, curves))
    return out


# --- Markdown -----------------------------------------------------------------------------------------------------
def _wrap(text: str) -> str:
    return textwrap.fill(text, 115, break_long_words=False, break_on_hyphens=False)


def device_label(device: str) -> str:
    return "CPU" if device == "cpu" else device.replace("_", " ")


def _short_device(device: str) -> str:
    """"NVIDIA_H100_80GB_HBM3" -> "H100"; a run continued on another device names both ("H100 + H200")."""
    return " + ".join("CPU" if d == "cpu" else d.removeprefix("NVIDIA_").split("_")[0] for d in device.split(" + "))


def _paper(text: str | None) -> str:
    return text.replace("±", " ± ") if text else "—"


def _interval(lo: float, hi: float, digits: int) -> str:
    lo, hi = sorted((lo, hi))
    return f"[{fmt(lo, digits)}, {fmt(hi, digits)}]"


def _wall(s: Stats) -> str:
    parts = []
    for dev, (secs, together, at_once) in s.wall.items():
        extra = f", {together} seeds per run" if together > 1 else ""
        extra += f", {at_once} runs at once" if at_once > 1 else ""
        parts.append(f"{secs:.0f} s ({_short_device(dev)}{extra})")
    return "; ".join(parts) or "—"


def _r_text(s: Stats, ref: Reference) -> tuple[str, str]:
    if not ref.normalized:
        return "n/a", "n/a"
    pooled = f"{fmt(ref.score(s.mean))} ± {fmt(ref.scale(s.ci95))}"
    seeds = _interval(ref.score(s.seed_ci[0]), ref.score(s.seed_ci[1]), 3) if s.seed_ci else _one(s)
    return pooled, seeds


def _one(s: Stats) -> str:
    """The across-seed CI's cell where there is nothing to resample."""
    return "— (1 run)" if s.runs == 1 else "— (1 evaluation: the seeds' returns are the same)"


def _ref_text(t: Table, env: str) -> str:
    ref = t.refs[env]
    if not ref.normalized:
        return f"Not normalised ({ref.reason}): R is n/a, compare the returns."
    best = Line(ref.best, False, None).label
    if ref.best.kp is not None:
        best += f" at K_p = {ref.best.kp:g}"
    return (f"R = 0 at {method_label('random', None)} (mean return {fmt(ref.random_return, 4)}), 100 at the best "
            f"non-EvoControl row, {best} (mean return {fmt(ref.best_return, 4)}).")


def _alpha_text(t: Table) -> str:
    alphas = sorted({r.alpha for s in t.sections for ln in s.lines if ln.cell and not ln.zero
                     for r in ln.cell.runs if ln.key.row.startswith("evocontrol") and r.alpha is not None})
    if not alphas:
        return ""
    return (f" EvoControl rows: β at the last section's blend, α = {', '.join(fmt(a) for a in alphas)} (1/K); "
            "its α = 0 rows: β_NN alone, the same runs.")


def section_markdown(t: Table, s: Section, all_rows: bool) -> str:
    """One section's detail table: every line (`all_rows`) or the measured ones."""
    ref = t.refs[s.env]
    extra = t.table == "3"
    head = ["Same PPO high-level alg. ρ with a low-level policy β of", "R ± 95 % CI", "R, 95 % CI across seeds",
            "mean return ± 95 % CI", "mean return, 95 % CI across seeds", "seeds", "episodes", "train wall time",
            "paper's R"]
    if extra:
        head += ["paper's return (Table 24)", "paper's train time, min (Table 25)"]
    out = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 2) + "---:|"]
    for ln in s.lines:
        if not all_rows and ln.cell is None:
            continue
        st = ln.stats
        if st is None:
            what = NOT_RUN if ln.cell is None else "not evaluated"
            cols = [what, "—", "—", "—", "—", "—", "—"]
        else:
            r_pooled, r_seeds = _r_text(st, ref)
            seeds = f"{st.seeds}" + (f" ({st.runs} runs)" if st.runs != st.seeds else "")
            ret_seeds = _interval(*st.seed_ci, 4) if st.seed_ci else _one(st)
            wall = "the same runs" if ln.zero else _wall(st)
            cols = [r_pooled, r_seeds, f"{fmt(st.mean, 4)} ± {fmt(st.ci95)}", ret_seeds, seeds, str(st.episodes),
                    wall]
        cols.append(_paper(ln.paper_r))
        if extra:
            cols += [_paper(ln.paper_return), _paper(ln.paper_minutes)]
        out.append(f"| {ln.label} | " + " | ".join(cols) + " |")
    return "\n".join(out) + "\n"


def _summary_key(ln: Line) -> tuple:
    """A line's row across the columns of a table: its row, α and Kd rule (not its column's env or Kp)."""
    return ln.key.row, ln.zero, ln.key.kd if ln.key.kp is not None else None


def summary_markdown(t: Table) -> str:
    """The paper's layout, rows x columns of R ± 95 % CI, each row with the paper's beneath it."""
    keys: list[tuple] = []
    for s in t.sections:
        keys += [k for k in map(_summary_key, s.lines) if k not in keys]
    head = ["Same PPO high-level alg. ρ with a low-level policy β of"] + [s.title for s in t.sections]
    out = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * len(t.sections)]
    for key in keys:
        ours, theirs, label = [], [], None
        for s in t.sections:
            ln = next((ln for ln in s.lines if _summary_key(ln) == key), None)
            label = label or (ln.label if ln else None)
            st = ln.stats if ln else None
            if st is None:
                ours.append(NOT_RUN if ln is None or ln.cell is None else "not evaluated")
            else:
                ref = t.refs[s.env]
                ours.append(_r_text(st, ref)[0] if ref.normalized else f"{fmt(st.mean, 4)} (return)")
            theirs.append(ln.paper_r if ln else None)
        out.append(f"| {label} | " + " | ".join(ours) + " |")
        if any(theirs):
            out.append("| ↳ paper | " + " | ".join(map(_paper, theirs)) + " |")
    return "\n".join(out) + "\n"


def table_markdown(t: Table) -> str:
    """One table: its caption, the paper's layout (tables of several columns), then each measured section's
    detail. R's reference points go in the caption where one environment spans the columns, else with each
    environment's detail."""
    devices = t.devices
    per_section = len({s.env for s in t.sections}) == len(t.sections) > 1
    caption = [f"Budget `{t.budget}`; "
               + (f"devices: {', '.join(device_label(d) for d in devices)}." if devices else "nothing run yet.")
               + _alpha_text(t)]
    if not per_section:
        caption += [_ref_text(t, e) for e in t.refs if any(s.env == e and s.measured for s in t.sections)]
    extra = sorted({ln.key.kd for s in t.sections for ln in s.lines if not ln.key.paper_definition},
                   key=lambda kd: kd or "")
    if extra:
        caption.append(f"Rows marked {' or '.join(KD_LABELS.get(kd, str(kd)) for kd in extra)} did not keep the "
                       "paper's tuned Kd across K_p (K_d ∝ √K_p: Kd derived from each K_p); they are scored on the "
                       "same scale but are never R's reference.")
    parts = [_wrap(" ".join(caption)), ""]
    if len(t.sections) == 1:
        parts.append(section_markdown(t, t.sections[0], all_rows=True))
        return "\n".join(parts)
    parts.append(summary_markdown(t))
    for s in t.sections:
        if s.measured:
            title = f"**{s.title}**" + (f" (`{s.env}`)" if per_section else "")
            parts += [_wrap(title + (f". {_ref_text(t, s.env)}" if per_section else ":")), "",
                      section_markdown(t, s, all_rows=False)]
    unrun = [s.title for s in t.sections if not s.measured]
    if unrun and len(unrun) < len(t.sections):
        parts.append(_wrap(f"Not run at all: {', '.join(unrun)}.") + "\n")
    return "\n".join(parts)


EXPLANATION = (
    "R ± 95 % CI and mean return ± 95 % CI: the paper's statistics, the mean over every evaluation episode of every "
    "training seed pooled (3 × 128 = 384 at the paper's protocol) and the normal 95 % CI of that mean. "
    f"95 % CI across seeds: a two-stage bootstrap ({BOOTSTRAP_RESAMPLES} resamples, fixed RNG seed) that resamples "
    "the training runs, then the episodes of each, percentile interval of the pooled mean; with one run it is not "
    "defined. Runs whose returns are the same numbers (Random, which trains nothing, on the same evaluation "
    "episodes for every seed) count once in both. R: 0 = the Random row, 100 = the best non-EvoControl row of the "
    "table and environment (all K_p columns of Table 5 together), computed from the pooled means; the paper "
    "prints 0.0 ± 0.0 for Random. "
    "Train wall time: the mean of the runs' training time on each device (seeds trained together share one time). "
    "\"not run\": no row of that cell in the results."
)


def block_id(budget: str, table: str) -> str:
    return f"{budget}-table{table}"


def render_blocks(rows: Iterable[dict], budgets: Iterable[str] | None = None) -> dict[str, str]:
    """Each (budget, table)'s Markdown by `block_id`; budgets default to those the rows hold."""
    rows = list(rows)
    cells = build_cells(rows)
    budgets = sorted(set(budgets) if budgets is not None else {b for b, _ in cells})
    blocks = {block_id(b, t): table_markdown(build_table(t, b, cells)) for b in budgets for t in TABLES}
    blocks.update({f"{b}-{t}": ablation_markdown(t, b, cells) for b in budgets for t in ABLATION_TABLES})
    return blocks


def render_document(rows: Iterable[dict], sources: list[str], budgets: Iterable[str] | None = None) -> str:
    blocks = render_blocks(rows, budgets)
    out = ["# Tables 3-5 and the appendix J ablations as measured", "",
           "Generated by `benchmarks/tables.py` from " + ", ".join(f"`{s}`" for s in sources) + ".", "",
           EXPLANATION, ""]
    for budget in sorted({k.rsplit("-table", 1)[0] for k in blocks if "-table" in k}):
        out += [f"## Budget `{budget}`", ""]
        for t in TABLES:
            out += [f"### {TABLE_TITLES[t]}", "", blocks[block_id(budget, t)]]
        for t in ABLATION_TABLES:
            out += [f"### {ABLATION_TITLES[t]}", "", blocks[f"{budget}-{t}"]]
    return "\n".join(out)


# --- generated blocks in a hand-written file ----------------------------------------------------------------------
_BLOCK = re.compile(r"(<!-- tables\.py: (?P<id>[\w.-]+) -->\n)(?P<body>.*?)(<!-- /tables\.py -->)", re.S)


def fill_blocks(text: str, blocks: dict[str, str]) -> str:
    """`text` with each `<!-- tables.py: ID -->` ... `<!-- /tables.py -->` block's body replaced by blocks[ID]."""
    unknown = [m["id"] for m in _BLOCK.finditer(text) if m["id"] not in blocks]
    if unknown:
        raise ResultsError(f"no table for the block(s) {', '.join(unknown)} (known: {', '.join(sorted(blocks))})")
    return _BLOCK.sub(lambda m: m.group(1) + blocks[m["id"]].rstrip("\n") + "\n" + m.group(4), text)


# --- appendix J's ablations ---------------------------------------------------------------------------------------
# Each ablation table sets its cells beside the Table 3 cells of the same budget and env they are scored against:
# R's 0 is Table 3's Random (no ablation changes a random policy); R's 100 the best of Table 3's non-EvoControl rows
# (J.1, J.8, J.10: the paper normalises those tables on its main baselines), or, in J.3, of the baselines retrained
# under that column's budget (the paper's Tables 10-19 normalise each on its own rows).
ABLATION_TITLES = {
    "j1": "Table 8 (J.1): β_NN trained by PPO instead of neuroevolution",
    "j3-1": "Tables 10-14 (J.3.1): equal low-level env steps, by es_pop_size",
    "j3-2": "Tables 15-19 (J.3.2): equal sequential low-level env steps, by es_pop_size",
    "j8": "Tables 26-27 (J.8): ρ trained by neuroevolution (PGPE) instead of PPO",
    "j10": "Figures 24-25 (J.10): EvoControl's trained β_NN under a random or zero ρ",
}
BASELINE_ROWS = ("pd_position", "pd_delta", "pd_int_velocity", "random", "torque_hf", "torque_lf")
J1_ROWS = ("evocontrol-full_state", "evocontrol-residual_state", "evocontrol-target_proprio", "evocontrol-target",
           "evocontrol-delta_position")  # Table 8's
EVO_ROWS = tuple(r for r in paper.ROWS if r.startswith("evocontrol"))
J8_EVO_ROWS = J1_ROWS[:4]  # Table 27's
J8_VERSIONS = {"a": "ρ by PGPE, 1M ρ steps (A)", "b": "ρ by PGPE, EvoControl's low-level ES sizes (B)"}
J10_VARIANTS = ("evocontrol-full_state", "evocontrol-target")  # Figures 24 and 25
J10_RHOS = {"rho_random": "random ρ (a_k ~ U[-1, 1])", "rho_zero": "zero ρ (a_k = 0)"}


@dataclass(frozen=True)
class AblationLine:
    label: str
    key: CellKey
    cell: Cell | None
    paper_r: str | None  # the paper's printed R, or None where it prints none
    zero: bool = False  # EvoControl's evaluation at Algorithm 2's last alpha = 0 (a row's `alpha_zero`)

    @property
    def stats(self) -> Stats | None:
        return self.cell.stats(self.zero) if self.cell else None


@dataclass
class AblationSection:
    title: str
    env: str
    lines: list[AblationLine]
    ref: Reference

    @property
    def measured(self) -> bool:
        return any(ln.cell is not None and ln.key.table != "3" for ln in self.lines)


def _paper_ablation(values: dict | None, row: str, env: str) -> str | None:
    if not values or row not in values or env not in paper.ABLATION_ENVS:
        return None
    return values[row][paper.ABLATION_ENVS.index(env)]


def _with_alpha_zero(lines: list[AblationLine]) -> list[AblationLine]:
    """After each measured EvoControl line that was also evaluated at alpha = 0, that evaluation (the paper prints
    none: its R column stays empty)."""
    out = []
    for ln in lines:
        out.append(ln)
        if ln.key.row.startswith("evocontrol") and ln.cell is not None and ln.cell.stats(True) is not None:
            out.append(AblationLine(ln.label + ", α = 0", ln.key, ln.cell, None, zero=True))
    return out


def _base_label(row: str) -> str:
    return Line(CellKey("3", "", row), False, None).label


def build_ablation(table: str, budget: str, cells: dict[tuple[str, CellKey], Cell]) -> list[AblationSection]:
    """An ablation table's sections (an env, or an env and a column), every paper row in each ("not run" where the
    jsonl has no cell), the Reacher 1D sections always and another env's only where it has an ablation cell."""
    own = {k: c for (b, k), c in cells.items() if b == budget}

    def t3(env, row):
        return own.get(CellKey("3", env, row))

    envs = ["reacher1d"] + sorted({k.env for k in own if k.table == table} - {"reacher1d"})
    sections = []
    for env in envs:
        t3_ref = reference([c for k, c in own.items() if k.table == "3" and k.env == env])
        base = [AblationLine(_base_label(r) + " (Table 3 cell)", CellKey("3", env, r), t3(env, r), p)
                for r, p in ((r, _paper_ablation(paper.TABLE8_R if table == "j1" else paper.TABLE26_R["ppo"]
                                                 if table == "j8" else None, r, env)) for r in BASELINE_ROWS)]
        if table == "j1":
            full = "evocontrol-full_state"
            lines = base + [AblationLine(_base_label(full) + ", β_NN by PGPE (Table 3 cell)", CellKey("3", env, full),
                                         t3(env, full), paper.TABLE3_R[full][paper.TABLE3_ENVS.index(env)]
                                         if env in paper.TABLE3_ENVS else None)]
            lines += [AblationLine(_base_label(r) + ", β_NN by PPO", CellKey("j1", env, r), own.get(CellKey("j1", env, r)),
                                   _paper_ablation(paper.TABLE8_R, r, env)) for r in J1_ROWS]
            sections.append(AblationSection(ENV_LABELS.get(env, env), env, lines, t3_ref))
        elif table in ("j3-1", "j3-2"):
            printed = paper.TABLE10_14_R if table == "j3-1" else paper.TABLE15_19_R
            numbers = paper.J3_1_TABLES if table == "j3-1" else paper.J3_2_TABLES
            pops = sorted(set(paper.J3_POP_SIZES) | {int(k.col[3:]) for k in own if k.table == table and k.env == env})
            for pop in pops:
                col = f"pop{pop}"
                keys = [CellKey("3", env, "random")] + [CellKey(table, env, r, col=col) for r in BASELINE_ROWS
                                                        if r != "random"] + [CellKey(table, env, r, col=col)
                                                                             for r in EVO_ROWS]
                lines = [AblationLine(_base_label(k.row) + (" (Table 3 cell)" if k.table == "3" else ""), k, own.get(k),
                                      _paper_ablation(printed.get(pop), k.row, env)) for k in keys]
                ref = reference([ln.cell for ln in lines if ln.cell is not None])
                number = f" (Table {numbers[pop]})" if pop in numbers else ""
                sections.append(AblationSection(f"{ENV_LABELS.get(env, env)}, es_pop_size = {pop}{number}", env,
                                                lines, ref))
        elif table == "j8":
            lines = list(base)
            for v, what in J8_VERSIONS.items():
                lines += [AblationLine(f"{_base_label(r)}, {what}", CellKey("j8", env, r, col=v),
                                       own.get(CellKey("j8", env, r, col=v)),
                                       _paper_ablation(paper.TABLE26_R.get(v), r, env)
                                       or _paper_ablation(paper.TABLE27_R.get(v), r, env))
                          for r in (*(r for r in BASELINE_ROWS if r != "random"), *J8_EVO_ROWS)]
            sections.append(AblationSection(ENV_LABELS.get(env, env), env, lines, t3_ref))
        else:  # j10: no printed values (the figures show one episode each)
            lines = [base[BASELINE_ROWS.index("random")]]
            for r in J10_VARIANTS:
                lines.append(AblationLine(_base_label(r) + ", trained ρ (Table 3 cell)", CellKey("3", env, r),
                                          t3(env, r), None))
                lines += [AblationLine(f"{_base_label(r)}, {what}", CellKey("j10", env, r, col=col),
                                       own.get(CellKey("j10", env, r, col=col)), None)
                          for col, what in J10_RHOS.items()]
            sections.append(AblationSection(ENV_LABELS.get(env, env), env, lines, t3_ref))
    for s in sections:
        s.lines = _with_alpha_zero(s.lines)
    return sections


def _section_ref_text(s: AblationSection) -> str:
    ref = s.ref
    if not ref.normalized:
        return f"Not normalised ({ref.reason}): R is n/a, compare the returns."
    best = _base_label(ref.best.row) + (", a Table 3 cell" if ref.best.table == "3" else "")
    return (f"R = 0 at {method_label('random', None)} (Table 3 cell, mean return {fmt(ref.random_return, 4)}), 100 "
            f"at {best} (mean return {fmt(ref.best_return, 4)}).")


def _ablation_summary(sections: list[AblationSection]) -> str:
    """J.3's layout, as the paper's tables side by side: rows x es_pop_size columns of R, the paper's beneath."""
    head = ["Same PPO high-level alg. ρ with a low-level policy β of"] + [s.title for s in sections]
    out = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * len(sections)]
    # alpha = 0 lines are where a column measured them: the summary, one line per row in every column, leaves them out
    columns = [[ln for ln in s.lines if not ln.zero] for s in sections]
    for i, ln0 in enumerate(columns[0]):
        ours = []
        for s, column in zip(sections, columns):
            st = column[i].stats
            ours.append(NOT_RUN if st is None else _r_text(st, s.ref)[0] if s.ref.normalized
                        else f"{fmt(st.mean, 4)} (return)")
        out.append(f"| {ln0.label} | " + " | ".join(ours) + " |")
        out.append("| ↳ paper | " + " | ".join(_paper(column[i].paper_r) for column in columns) + " |")
    return "\n".join(out) + "\n"


def ablation_markdown(table: str, budget: str, cells: dict[tuple[str, CellKey], Cell]) -> str:
    """An ablation table: J.3's summary of every es_pop_size column per env first; then each section with an
    ablation cell measured (and Reacher 1D's always, but in J.3) in detail, ours beside the paper's R."""
    sections = build_ablation(table, budget, cells)
    devices = sorted({r.device for s in sections for ln in s.lines if ln.cell for r in ln.cell.runs})
    caption = (f"Budget `{budget}`; " + (f"devices: {', '.join(device_label(d) for d in devices)}." if devices
                                         else "nothing run yet."))
    if table == "j10":
        caption += (" The paper prints no values for J.10 (its figures show one evaluation episode each): the "
                    "paper's R column is empty.")
    parts = [_wrap(caption), ""]
    j3 = table.startswith("j3")
    if j3:
        for env in dict.fromkeys(s.env for s in sections):
            mine = [s for s in sections if s.env == env]
            if env == "reacher1d" or any(s.measured for s in mine):
                parts.append(_ablation_summary(mine))
    unrun = []
    for s in sections:
        if not s.measured and (j3 or s.env != "reacher1d"):
            unrun.append(s.title)
            continue
        parts += [_wrap(f"**{s.title}**. {_section_ref_text(s)}"), ""]
        head = ["Same PPO high-level alg. ρ with a low-level policy β of (unless the row says)", "R ± 95 % CI",
                "R, 95 % CI across seeds", "mean return ± 95 % CI", "seeds", "episodes", "train wall time",
                "paper's R"]
        out = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * (len(head) - 1)]
        for ln in s.lines:
            st = ln.stats
            if st is None:
                cols = [NOT_RUN if ln.cell is None else "not evaluated"] + ["—"] * 5
            else:
                r_pooled, r_seeds = _r_text(st, s.ref)
                seeds = f"{st.seeds}" + (f" ({st.runs} runs)" if st.runs != st.seeds else "")
                wall = "evaluation only" if ln.key.table == "j10" else _wall(st)
                cols = [r_pooled, r_seeds, f"{fmt(st.mean, 4)} ± {fmt(st.ci95)}", seeds, str(st.episodes), wall]
            out.append(f"| {ln.label} | " + " | ".join(cols + [_paper(ln.paper_r)]) + " |")
        parts.append("\n".join(out) + "\n")
    if unrun:
        parts.append(_wrap(f"No ablation cell run yet in: {'; '.join(unrun)}.") + "\n")
    return "\n".join(parts)
