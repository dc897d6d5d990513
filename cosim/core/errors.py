"""The two kinds of error of the co-simulation, plus user mistakes.

- :class:`UserError`: bad input (a scenario file, a flag, a checkpoint). The CLI prints the message and
  exits with code 2, without a traceback.
- :class:`RecoverableError`: a fault the step loop survives (a bad message, a late controller); it is
  counted and logged as an event, and the run goes on.
- :class:`FatalError`: the run cannot go on (SUMO died); the recorder still closes the run folder.
"""


class UserError(Exception):
    """A mistake in user input: shown without traceback, exit code 2."""


class RecoverableError(Exception):
    """A fault the step loop survives: counted, logged as an event, the run goes on."""


class FatalError(Exception):
    """The run cannot go on; finished steps are kept and the summary marks the run interrupted."""


class BadMessage(RecoverableError):
    """A bus payload that was rejected; ``reason`` is a short stable key for counting."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
