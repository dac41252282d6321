"""The project's own exception types.

Every user-facing failure is one of these, with a one-line message that names the file (or
input) and the problem. The CLI prints ``str(err)`` and exits with status 2; the app shows it
as a notification.
"""

from __future__ import annotations

import os


class ImuPanoramaError(Exception):
    """Base class of every error this project raises on purpose."""


class DataError(ImuPanoramaError, ValueError):
    """An input file or array is missing, malformed or inconsistent.

    ``str(err)`` is ``"<source>: <problem>"`` on one line.
    """

    def __init__(self, source: str | os.PathLike[str] | None, problem: str) -> None:
        self.source = None if source is None else os.fspath(source)
        self.problem = " ".join(str(problem).split())  # always one line
        super().__init__(f"{self.source}: {self.problem}" if self.source else self.problem)


class SizeLimitError(DataError):
    """An input is larger than the configured limit (refused before it exhausts memory)."""


class EstimationError(ImuPanoramaError):
    """The estimator could not produce a finite result (e.g. divergence with no good state)."""


class OutputExistsError(ImuPanoramaError, FileExistsError):
    """Refusing to overwrite an existing output file (pass ``force`` to allow it)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        super().__init__(f"{self.path}: exists; refusing to overwrite (use --force)")
