"""Running evoctl for real, without compiling anything: the status lines and their time left from environment steps,
`evoctl config`, config errors all at once with suggestions, TensorBoard after a resume. (The tests that train,
continue and refuse runs are in test_cli.py, beside the compiled tiny run they share.)"""

from __future__ import annotations

import io

import pytest
import yaml
from tb_events import tb_scalars

from evoctl.cli import main, status_every
from evoctl.config import ConfigError, from_dict, load_config
from evoctl.io.metrics import MetricsLogger, read_metrics
from evoctl.learn.schedule import DONE, ES_PHASE, PPO_PHASE, Schedule
from evoctl.training.progress import Bar, Estimate, StatusLines, reporter

TINY = "configs/tiny.yaml"
# Three sections of 4 PPO updates and 3 generations; a generation simulates 50x an update's environment steps
# (alpha = 1 in section 0: its generations are skipped).
SCHEDULE = Schedule(evocontrol=True, sections=3, updates_per_section=4, generations=3, linear_anneal=True,
                    steps_per_update=1_000, steps_per_generation=50_000)
PPO_S, ES_S = 1.0, 10.0  # seconds a unit takes: 1000 steps/s in PPO, 5000 steps/s in ES


def units(schedule: Schedule):
    """Each unit's (kind, progress) in the training loop's order, with the figures its metrics would carry."""
    alpha = schedule.alphas
    for k in range(schedule.sections):
        for s in range(1, schedule.updates_per_section + 1):
            yield "ppo", schedule.progress(k, PPO_PHASE, s, alpha[k]), {"episodes": 4.0, "returned_episode_return": -k}
        yield "phase", schedule.progress(k, ES_PHASE, 0, alpha[k]), {}
        if schedule.evolves(k):
            for g in range(1, schedule.generations + 1):
                yield "es", schedule.progress(k, ES_PHASE, g, alpha[k]), {"fitness_mean": g - 10.0,
                                                                           "gen_best_fitness": g - 5.0}
        last = k + 1 == schedule.sections
        after = schedule.progress(k, DONE, 0, alpha[k]) if last else schedule.progress(k + 1, PPO_PHASE, 0,
                                                                                         alpha[k + 1])
        yield "section", after, {}


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def simulate(report, clock: Clock, until=None):
    """Feed `report` every unit, the clock advancing by each unit's duration; stop after the unit `until` names."""
    for kind, info, metrics in units(SCHEDULE):
        clock.t += {"ppo": PPO_S, "es": ES_S}.get(kind, 0.0)
        report({**info, "kind": kind, "metrics": metrics, "wall_time": clock.t})
        if until is not None and until(kind, info):
            return info


def test_the_time_left_comes_from_environment_steps_at_each_kinds_rate():
    clock = Clock()
    e = Estimate(SCHEDULE, clock)
    e.start(SCHEDULE.progress(0, PPO_PHASE, 0, 1.0))
    assert e.total == 12 * 1_000 + 6 * 50_000 and e.seconds_left() is None and e.text() == "eta ?"
    # Section 0's PPO done (alpha = 1: no generations): PPO measured, ES not yet, so the time left is a lower bound,
    # the PPO updates left at PPO's rate, and not ES's steps at PPO's rate (which would say 308 s).
    simulate(e.update, clock, until=lambda kind, info: kind == "ppo" and info["section"] == 0 and info["step"] == 4)
    assert e.lower_bound and e.seconds_left() == pytest.approx(8 * 1_000 / 1_000) and e.text() == "eta >0:00:08"
    clock = Clock()
    e = Estimate(SCHEDULE, clock)
    e.start(SCHEDULE.progress(0, PPO_PHASE, 0, 1.0))
    # Two generations of section 1 done: the first of each kind is not measured (it may wait for a compile).
    simulate(e.update, clock, until=lambda kind, info: kind == "es" and info["step"] == 2)
    assert e.steps == 8 * 1_000 + 2 * 50_000
    left_ppo, left_es = 4 * 1_000 / 1_000, 4 * 50_000 / 5_000  # section 2's updates; one + three generations
    assert e.seconds_left() == pytest.approx(left_ppo + left_es) and not e.lower_bound
    clock.t += 5.0  # in the middle of the next generation: the estimate counts down
    assert e.seconds_left() == pytest.approx(left_ppo + left_es - 5.0)


def test_status_lines_every_n_seconds_and_at_each_section_end():
    clock, out = Clock(), io.StringIO()
    lines = StatusLines(SCHEDULE, SCHEDULE.progress(0, PPO_PHASE, 0, 1.0), out, every=30.0, clock=clock)
    lines.tick()
    assert out.getvalue() == ""  # nothing is due yet
    clock.t = 30.0
    lines.tick()  # between two units (the heartbeat thread's call): the start still, nothing measured yet
    first = out.getvalue().splitlines()
    assert len(first) == 1 and first[0].startswith("section 1/3 ppo 0/4 alpha 1.000") and "eta ?" in first[0]
    simulate(lines, clock)
    printed = out.getvalue().splitlines()[1:]
    ends = [line for line in printed if " ppo 0/4 " in line or " done " in line]
    assert [line.split(" | ")[0] for line in ends] == ["section 2/3 ppo 0/4 alpha 0.667", "section 3/3 ppo 0/4 alpha "
                                                       "0.333", "section 3/3 done alpha 0.333"]
    # Section 0 (alpha = 1) ends with PPO measured and ES not: a lower bound, its 8 PPO updates left; after section
    # 1's generations both are measured and the estimate is no bound.
    assert ends[0].endswith("eta >0:00:08") and " eta >" not in ends[1], ends
    assert len(printed) > len(ends)  # and lines every 30 s between them (the run takes 72 s)
    last = printed[-1]
    assert "env steps 312.00k/312.00k (100%)" in last and "eta 0:00:00" in last
    assert "return -2.000" in last and "fitness -7.000" in last and "best -2.000" in last


def test_each_status_line_is_one_write():
    """A line and its newline go out in one write: a signal handler's exit line (evoctl.cli) can then land only
    between two status lines, never inside one (print() writes the newline apart)."""
    class Writes(io.StringIO):
        def __init__(self):
            super().__init__()
            self.calls = []

        def write(self, text):
            self.calls.append(text)
            return super().write(text)

    clock, out = Clock(), Writes()
    lines = StatusLines(SCHEDULE, SCHEDULE.progress(0, PPO_PHASE, 0, 1.0), out, every=30.0, clock=clock)
    simulate(lines, clock)
    assert len(out.calls) > 3
    assert all(text.endswith("\n") and text.count("\n") == 1 for text in out.calls), out.calls[:4]


def test_status_lines_are_what_a_pipe_gets_and_a_terminal_gets_the_bar():
    class Terminal(io.StringIO):
        def isatty(self):
            return True

    start = SCHEDULE.progress(0, PPO_PHASE, 0, 1.0)
    assert isinstance(reporter(SCHEDULE, start, io.StringIO(), 30.0), StatusLines)
    bar = reporter(SCHEDULE, start, Terminal(), 30.0)
    assert isinstance(bar, Bar)
    with bar:
        simulate(bar, Clock())
    task = bar.progress.tasks[0]
    assert task.completed == task.total == SCHEDULE.env_steps_total  # the bar counts environment steps
    assert bar.estimate.seconds_left() == 0.0


def test_status_every_flag_and_env():
    assert status_every(None, {}) == 30.0
    assert status_every(None, {"EVOCTL_STATUS_EVERY": "5"}) == 5.0
    assert status_every(2.5, {"EVOCTL_STATUS_EVERY": "5"}) == 2.5
    for flag, env in ((0.0, {}), (None, {"EVOCTL_STATUS_EVERY": "soon"}), (None, {"EVOCTL_STATUS_EVERY": "-1"})):
        with pytest.raises(Exception, match="--status-every|EVOCTL_STATUS_EVERY"):
            status_every(flag, env)


def test_evoctl_config_prints_every_key_with_its_description_type_and_default(capsys):
    assert main(["config", TINY, "--set", "ppo.lr=0.001"]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    at = lines.index("  total_steps: 2048")
    assert lines[at - 1] == "  # high-level (rho) steps over the whole run. int > 0; default 1000000"
    assert "  lr: 0.001" in lines and "# Adam's learning rate. float > 0; default 0.0003" in out
    assert "one of 'linear', 'none'; default linear" in out
    assert from_dict(yaml.safe_load(out)) == load_config(TINY, ["ppo.lr=0.001"])  # the text is the config itself
    assert main(["config"]) == 0 and "  total_steps: 1000000" in capsys.readouterr().out  # the paper's values


def test_config_errors_are_all_listed_and_a_typo_gets_the_nearest_key(capsys):
    args = ["--set", "es.popsize=4", "--set", "ppo.lr=fast", "--set", "control.G=0", "--set", "num_envs=8",
            "--set", "oops"]
    assert main(["config", TINY, *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "evoctl: error: --set oops: expected KEY=VALUE",
        "evoctl: error: control.G: Input should be greater than 0",
        "evoctl: error: ppo.lr: Input should be a valid number, unable to parse string as a number",
        "evoctl: error: es.popsize: unknown key (did you mean es.pop_size?)",
        "evoctl: error: num_envs: unknown key (did you mean ppo.num_envs or low_ppo.num_envs?)",
    ]
    with pytest.raises(ConfigError, match=r"^ppp: unknown key \(did you mean ppo\?\)$"):
        load_config(None, ["ppp.lr=1"])


def test_tensorboard_shows_each_step_once_after_a_resume(tmp_path):
    with MetricsLogger(tmp_path) as lg:
        for s in range(1, 6):
            lg.log("ppo", s, {"loss": float(s)})
            lg.log("es", s, {"fit": 10.0 * s})
        lg.log("eval", 4, {"ret": -1.0})  # a kind the resume does not truncate
    # Resumed at once (the same second: a second event file must not overwrite the first) from step 2 of ppo and
    # step 4 of es, both logged again from there with other values.
    with MetricsLogger(tmp_path, truncate_after={"ppo": 2, "es": 4}) as lg:
        for s in range(3, 6):
            lg.log("ppo", s, {"loss": 100.0 * s})
        lg.log("es", 5, {"fit": 500.0})
    shown = tb_scalars(tmp_path / "tb")
    assert all(len(v) == 1 for v in shown.values()), {k: v for k, v in shown.items() if len(v) > 1}
    values = {k: v[0] for k, v in shown.items()}
    assert values == {
        **{("ppo/loss", s): v for s, v in ((1, 1.0), (2, 2.0), (3, 300.0), (4, 400.0), (5, 500.0))},
        **{("es/fit", s): v for s, v in ((1, 10.0), (2, 20.0), (3, 30.0), (4, 40.0), (5, 500.0))},
        ("eval/ret", 4): -1.0,
    }
    parquet = {(r["kind"], r["name"], r["step"]): r["value"] for r in read_metrics(tmp_path)}
    assert {(f"{k}/{n}", s): v for (k, n, s), v in parquet.items()} == values  # TensorBoard shows the parquet file


def test_solver_options_are_a_suite_envs_and_a_reacher_refuses_them(capsys):
    cfg = load_config(TINY, ["env=hopper", "env_options.ls_iterations=8", "env_options.jacobian=sparse"])
    assert cfg.env_options.solver_options() == {"jacobian": "sparse", "ls_iterations": 8}
    assert load_config(TINY, ["env=hopper"]).env_options.solver_options() == {}  # brax's own
    assert main(["config", TINY, "--set", "env=reacher1d", "--set", "env_options.solver_iterations=2"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [
        "evoctl: error: env_options.solver_iterations: only the Brax suite envs take solver options; reacher1d's "
        "are in its MJCF"]
