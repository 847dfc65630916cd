"""Domain exceptions. Command-line entry points turn these into one error line and exit 1."""

from __future__ import annotations

__all__ = ["FgoError", "InputError", "OutputExistsError"]


class FgoError(Exception):
    """Base class of every error the toolkit raises on purpose."""


class InputError(FgoError):
    """A file or argument the user gave is missing, malformed, truncated or inconsistent."""


class OutputExistsError(FgoError):
    """An output path exists and the user did not allow overwriting it."""
