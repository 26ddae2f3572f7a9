"""The training loop: a run directory's state machine stepped to the end on an executor."""

from evoctl.rundir import RunDirError
from evoctl.training.executor import Executor, InProcessExecutor
from evoctl.training.group import RunGroup, open_training_run
from evoctl.training.machine import advance, run_to_end
from evoctl.training.run import Diverged, Run
from evoctl.training.stop import Interrupted, StopSignals

__all__ = ["Diverged", "Executor", "InProcessExecutor", "Interrupted", "Run", "RunDirError", "RunGroup", "StopSignals",
           "advance", "open_training_run", "run_to_end"]
