"""What a run shows while it trains: a rich progress bar on a terminal; anywhere else (nohup, `| tee`, `ray job logs`,
`kubectl logs`) one plain status line every `every` seconds and at each section's end.

Both estimate the time left from environment steps, not units: an ES generation simulates many times the steps of a
PPO update, so each kind of unit has its own measured rate, and the time left is each kind's remaining steps at its
rate. Until both kinds are measured the estimate is a lower bound, shown `eta >0:02:50`: one kind's rate says little
about the other's (on a GPU at the paper's sizes a PPO update's env steps ran 6-12x slower than a generation's on
Pusher and Walker2d, so ES steps at PPO's rate made a 30-minute run's first estimate nearly 3 hours).

The training loop calls a reporter once a unit with the unit's progress (`Run.train`'s `progress(info)`); that call
only updates a few numbers (and prints a line when one is due), so it costs the loop nothing it would notice.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Callable, TextIO

from evoctl.learn.schedule import DONE, PHASE_OF_NAME, Schedule


class Estimate:
    """Environment steps done, and the seconds left, from the units' progress reports. A unit's time counts toward
    the rate of its kind (PPO or ES), except the first of each kind (it may have waited for its program to compile);
    units that simulate nothing (phase changes, section ends) count toward neither. While a kind with steps left has
    no rate yet, the seconds left are the measured kinds' alone: a lower bound (`lower_bound`)."""

    def __init__(self, schedule: Schedule, clock: Callable[[], float] = time.monotonic):
        self.schedule, self.clock = schedule, clock
        self.total = schedule.env_steps_total
        self.totals = schedule.env_steps_split(schedule.sections, DONE, 0)  # (PPO, ES)
        self.done = (0, 0)
        self._seconds, self._steps = [0.0, 0.0], [0, 0]  # measured per kind: PPO, ES
        self._seen = [False, False]  # a unit of the kind has run (the first is not measured)
        self._last: float | None = None  # when the newest report came
        # (when, seconds left then, a lower bound?): one object, read by other threads
        self._left: tuple[float, float, bool] | None = None

    @property
    def steps(self) -> int:
        return sum(self.done)

    def start(self, info: dict) -> None:
        """Where the run stands before its first unit (no time measured yet)."""
        self.done = self.schedule.env_steps_split(info["section"], PHASE_OF_NAME[info["phase"]], info["step"])
        if self.steps >= self.total:
            self._left = (self.clock(), 0.0, False)

    def update(self, info: dict) -> None:
        now = self.clock()
        done = self.schedule.env_steps_split(info["section"], PHASE_OF_NAME[info["phase"]], info["step"])
        for kind in (0, 1):
            if done[kind] > self.done[kind]:
                if self._seen[kind]:
                    self._seconds[kind] += now - self._last
                    self._steps[kind] += done[kind] - self.done[kind]
                self._seen[kind] = True
        self.done, self._last = done, now
        left = self._seconds_left()
        self._left = None if left is None else (now, *left)

    def _seconds_left(self) -> tuple[float, bool] | None:
        """(seconds, a lower bound?), or None where only kinds not measured yet have steps left."""
        left, bound = 0.0, False
        for kind in (0, 1):
            remaining = max(self.totals[kind] - self.done[kind], 0)
            if self._steps[kind] and self._seconds[kind]:
                left += remaining * self._seconds[kind] / self._steps[kind]
            elif remaining:
                bound = True
        if bound and left == 0.0:
            return None
        return left, bound

    def seconds_left(self, now: float | None = None) -> float | None:
        """The estimate of the newest report, less the time since (None: nothing measured yet)."""
        at = self._left
        if at is None:
            return None
        now = self.clock() if now is None else now
        return max(at[1] - (now - at[0]), 0.0)

    @property
    def lower_bound(self) -> bool:
        """The seconds left leave out a kind of unit not measured yet."""
        at = self._left
        return at is not None and at[2]

    def text(self, now: float | None = None) -> str:
        """`eta 0:29:32`, `eta >0:02:50` (a lower bound) or `eta ?`."""
        return f"eta {'>' if self.lower_bound else ''}{clock_text(self.seconds_left(now))}"


def clock_text(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    h, m = divmod(s // 60, 60)
    return f"{h}:{m:02d}:{s % 60:02d}"


def count_text(n: float) -> str:
    for unit, size in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if n >= size:
            return f"{n / size:.2f}{unit}"
    return str(int(n))


class Figures:
    """The newest figures of the run's units, kept while units that don't report them run: the PPO rollouts' mean
    return, the last generation's mean fitness, and the best fitness of the newest ES phase so far."""

    def __init__(self):
        self.values: dict[str, float] = {}
        self._section = None

    def update(self, info: dict) -> None:
        m = info["metrics"]
        if m.get("episodes", 0) > 0 and "returned_episode_return" in m:
            self.values["return"] = m["returned_episode_return"]
        if "fitness_mean" in m:
            self.values["fitness"] = m["fitness_mean"]
        if "gen_best_fitness" in m:
            same = self._section == info["section"] and "best" in self.values
            self.values["best"] = max(self.values["best"], m["gen_best_fitness"]) if same else m["gen_best_fitness"]
            self._section = info["section"]

    def text(self, short: bool = False) -> str:
        names = {"return": "ret", "fitness": "fit"} if short else {}
        return " ".join(f"{names.get(k, k)} {v:.3f}" for k, v in self.values.items())


def where_text(schedule: Schedule, info: dict) -> str:
    """`section 2/4 es 1/2 alpha 0.750`: where the run stands."""
    if info["phase"] == "done":
        return f"section {schedule.sections}/{schedule.sections} done alpha {info['alpha']:.3f}"
    # A phase keeps its name whatever trains in it (rho's PGPE, beta_NN's PPO): `ppo` high level, `es` low level.
    of = schedule.updates_per_section if info["phase"] == "ppo" else schedule.low_units
    return f"section {info['section'] + 1}/{schedule.sections} {info['phase']} {info['step']}/{of} " \
           f"alpha {info['alpha']:.3f}"


class StatusLines:
    """Plain status lines on `stream`: one at each section's end and at the end, and one whenever `every` seconds
    have passed since the last (between two units too, by a background thread: `with StatusLines(...)`)."""

    def __init__(self, schedule: Schedule, start: dict, stream: TextIO, every: float,
                 clock: Callable[[], float] = time.monotonic):
        self.schedule, self.every, self.clock = schedule, every, clock
        self.stream = stream
        self.estimate = Estimate(schedule, clock)
        self.estimate.start(start)
        self.figures = Figures()
        self.info = start
        self.began = self.printed = clock()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __call__(self, info: dict) -> None:
        with self._lock:
            self.info = info
            self.estimate.update(info)
            self.figures.update(info)
            if info["kind"] == "section" or info["phase"] == "done" or self.clock() - self.printed >= self.every:
                self._print()

    def tick(self) -> None:
        """A line if `every` seconds have passed since the last one."""
        with self._lock:
            if self.clock() - self.printed >= self.every:
                self._print()

    def line(self) -> str:
        now = self.clock()
        e = self.estimate
        percent = 100.0 * e.steps / e.total if e.total else 100.0
        parts = [where_text(self.schedule, self.info), self.figures.text(),
                 f"env steps {count_text(e.steps)}/{count_text(e.total)} ({percent:.0f}%)",
                 f"elapsed {clock_text(now - self.began)}", e.text(now)]
        return " | ".join(p for p in parts if p)

    def _print(self) -> None:
        # One write, newline included: print()'s two writes let a signal handler's line land between them.
        self.stream.write(self.line() + "\n")
        self.stream.flush()
        self.printed = self.clock()

    def _beat(self) -> None:
        while not self._stop.wait(min(1.0, self.every)):
            self.tick()

    def __enter__(self) -> "StatusLines":
        self._thread = threading.Thread(target=self._beat, name="evoctl-status", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()


class Bar:
    """The rich progress bar: env steps done of the run's, the figures, and the time left from env steps."""

    def __init__(self, schedule: Schedule, start: dict, stream: TextIO):
        from rich.console import Console
        from rich.progress import BarColumn, Progress, ProgressColumn, TextColumn, TimeElapsedColumn
        from rich.text import Text

        self.schedule = schedule
        self.estimate = Estimate(schedule)
        self.estimate.start(start)
        self.figures = Figures()
        estimate = self.estimate

        class Left(ProgressColumn):
            def render(self, task):
                return Text(estimate.text(), style="progress.remaining")

        total = self.estimate.total
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(bar_width=24),
                                 TextColumn(f"{{task.fields[steps]}}/{count_text(total)} env steps"),
                                 TimeElapsedColumn(), Left(), console=Console(file=stream),
                                 transient=False)
        self.task = self.progress.add_task(where_text(schedule, start), total=total or 1,
                                           completed=self.estimate.steps, steps=count_text(self.estimate.steps))

    def __call__(self, info: dict) -> None:
        self.estimate.update(info)
        self.figures.update(info)
        steps = self.estimate.steps
        description = " ".join(p for p in (where_text(self.schedule, info), self.figures.text(short=True)) if p)
        self.progress.update(self.task, completed=steps, steps=count_text(steps), description=description)

    def __enter__(self) -> "Bar":
        self.progress.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.progress.__exit__(*exc)


def reporter(schedule: Schedule, start: dict, stream: TextIO, every: float):
    """The progress report on `stream`: the bar on a terminal, else a status line every `every` seconds."""
    isatty = getattr(stream, "isatty", None)
    if isatty is not None and isatty():
        return Bar(schedule, start, stream)
    return StatusLines(schedule, start, stream, every)
