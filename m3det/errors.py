"""User-facing errors.

Every mistake a user can make (a bad file, a wrong config value, a missing frame) raises a subclass of
:class:`M3DetError`. The CLI prints its message on one line and exits with code 2; a traceback means a bug
in m3det, never in the user's input.
"""

from __future__ import annotations

from pathlib import Path


class M3DetError(Exception):
    """Base class of the errors caused by user input. The message is one line and names what is wrong."""

    exit_code = 2


class ConfigError(M3DetError):
    """A config file or a ``--set`` override does not validate. The message names the key path."""


class DataError(M3DetError):
    """A dataset file is missing, truncated or malformed. The message names the file (and field or line)."""

    def __init__(self, path: str | Path | None, problem: str, *, line: int | None = None):
        self.path = None if path is None else str(path)
        self.problem = problem
        self.line = line
        super().__init__(f"{self.site or '<input>'}: {problem}")

    @property
    def site(self) -> str | None:
        """``path`` or ``path:line``: where the problem is, for passing on with ``problem`` (a skip log's entry)."""
        if self.path is None or self.line is None:
            return self.path
        return f"{self.path}:{self.line}"

    def __reduce__(self):
        # rebuilt from its own fields, so it crosses process boundaries (ablate --jobs workers)
        return _data_error, (self.path, self.problem, self.line)


def _data_error(path: str | None, problem: str, line: int | None) -> DataError:
    return DataError(path, problem, line=line)


class CheckpointError(M3DetError):
    """A checkpoint does not fit the model (missing, unexpected or mis-shaped keys) or cannot be read."""


class OutputError(M3DetError):
    """An output path cannot be written as asked: a folder where a file is expected (or the reverse), an input
    file or folder it would overwrite, or a folder holding files m3det did not write."""
