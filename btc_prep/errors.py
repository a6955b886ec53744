"""One exception type for bad input files, so the CLI can print one line and exit non-zero."""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """A problem with an input file; the message names the file and, where known, the line."""

    def __init__(self, path: str | Path, message: str, line: int | None = None):
        self.path = str(path)
        self.line = line
        self.reason = message
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")

    def __reduce__(self):
        # Rebuild from the parts, so the error survives the trip back from a worker process.
        return (type(self), (self.path, self.reason, self.line))
