"""Errors in what the user asked for: printed without a traceback by the CLI, exit code 2."""


class UserError(Exception):
    """A bad file, option or request; the message says what and how to fix it."""


class Terminated(KeyboardInterrupt):
    """SIGTERM (what `timeout`, batch schedulers and container stops send), raised where the program
    is, as Ctrl-C raises KeyboardInterrupt: a run stops the same way, its file closed with status
    "interrupted"."""


class SimulationError(RuntimeError):
    """The run cannot go on (a device flag was raised); the output written so far is kept.
    fluid_time_step: for a fluid step past an explicit limit, the shorter step [s] to go on with."""

    def __init__(self, message: str, *, fluid_time_step: float | None = None):
        super().__init__(message)
        self.fluid_time_step = fluid_time_step


def format_point(x) -> str:
    """A position or vector in an error message: (x, y, z) to 4 significant digits."""
    return "(" + ", ".join(f"{float(c):.4g}" for c in x) + ")"
