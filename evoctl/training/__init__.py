"""The training loop: a run directory's state machine stepped to the end on an executor."""

from evoctl.rundir import RunDirError
from evoctl.training.executor import Executor, InProcessExecutor
from evoctl.training.group import RunGroup, open_training_run
from evoctl.training.machine import advance, run_to_end
from evoctl.training.run import Run

__all__ = ["Executor", "InProcessExecutor", "Run", "RunDirError", "RunGroup", "advance", "open_training_run",
           "run_to_end"]
