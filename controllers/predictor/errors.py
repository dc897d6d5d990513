"""The predictor's user-facing error."""

from __future__ import annotations

from pathlib import Path

from cosim.core.errors import UserError


class PredictorError(UserError):
    """A missing, corrupt or mismatched dataset or checkpoint; names the file and what is wrong."""

    def __init__(self, path: str | Path | None, what: str) -> None:
        self.path = None if path is None else str(path)
        self.what = what
        super().__init__(f"{self.path}: {what}" if self.path is not None else what)
