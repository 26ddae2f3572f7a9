"""The service's one error: the Ray service cannot go on (one line, shown to the user; exit status 1)."""


class ServiceError(RuntimeError):
    """The run's newest checkpoint is intact: `evoctl resume` continues once the cause is fixed."""
