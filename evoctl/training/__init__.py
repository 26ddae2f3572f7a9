"""The training loop: a run directory's state machine stepped to the end on an executor."""

from evoctl.rundir import RunDirError
from evoctl.training.executor import Executor, InProcessExecutor
from evoctl.training.machine import advance, run_to_end
from evoctl.training.run import Run

__all__ = ["Executor", "InProcessExecutor", "Run", "RunDirError", "advance", "run_to_end"]
