"""Stop requests: SIGTERM and SIGINT as ``KeyboardInterrupt``, held back while run data is being written."""

from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager


class Interrupts:
    """SIGTERM and SIGINT as ``KeyboardInterrupt``, held back while run data is being written.

    The handler raises wherever the main thread is — waiting for the controllers, inside SUMO's step — so
    a stop request never waits for a deadline; inside ``held()`` it is noted and raised when the block
    ends, so a step is never half recorded (its rows on disk but not counted in summary.json's ``steps``).
    """

    def __init__(self) -> None:
        self.depth = 0
        self.pending = False

    def handler(self, signum: int, frame: object) -> None:
        """The signal handler: raise now, or note it for the end of the held block."""
        if self.depth:
            self.pending = True
            return
        raise KeyboardInterrupt

    @contextmanager
    def held(self) -> Iterator[None]:
        """A block no stop request interrupts; one that arrived inside is raised at its (outermost) end."""
        self.depth += 1
        try:
            yield
        finally:
            self.depth -= 1
        if not self.depth and self.pending:
            self.pending = False
            raise KeyboardInterrupt

    @contextmanager
    def installed(self) -> Iterator[None]:
        """This handler for SIGTERM and SIGINT inside the block, the previous ones after it.

        SIGINT explicitly too: a process started with SIGINT ignored (a background job, or a parent that
        ignores it) would otherwise never get Python's KeyboardInterrupt.
        """
        old = {sig: signal.signal(sig, self.handler) for sig in (signal.SIGTERM, signal.SIGINT)}
        try:
            yield
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)


INTERRUPTS = Interrupts()
"""The one handler ``cosim run`` installs; without it (a run started from Python) ``held`` only counts."""
