"""Domain exceptions. Command-line entry points turn these into one error line and exit 1."""

from __future__ import annotations

__all__ = ["FgoError", "InputError", "OutputExistsError", "OutputBusyError", "OutputWriteError", "Interrupted"]


class FgoError(Exception):
    """Base class of every error the toolkit raises on purpose."""


class InputError(FgoError):
    """A file or argument the user gave is missing, malformed, truncated or inconsistent."""


class OutputExistsError(FgoError):
    """An output path exists and the user did not allow overwriting it."""


class OutputBusyError(OutputExistsError):
    """Another process is writing the same output right now (and ``--force`` was not given)."""


class OutputWriteError(FgoError):
    """An output could not be written (no permission, read-only or full file system); nothing
    of the old outputs was changed."""


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived while a command ran.

    A ``BaseException`` (like :class:`KeyboardInterrupt`), so ``except Exception`` blocks do
    not swallow it while ``finally`` blocks and context managers still remove temporaries;
    :func:`plumbing.cli_support.run_cli` turns it into one ``interrupted`` line and exit code
    ``128 + signum`` (130 for SIGINT, 143 for SIGTERM).
    """

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = int(signum)
