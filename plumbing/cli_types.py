"""Option validation shared by every ``fgo-*`` parser: argparse ``type=`` helpers and a parser
whose errors are one ``fgo-xxx: error: ...`` line with exit code 1.

argparse's own convention is a usage block and exit code 2; the toolkit promises one error
line and exit 1 for every kind of bad input (README, issue 15), so every parser is a
:class:`FgoArgumentParser`. The ``type=`` helpers reject what ``float()``/``int()`` accept but
no option can mean: ``nan``, ``inf``, zero or negative sizes, probabilities outside (0, 1),
and sizes so large that they only allocate memory (e.g. ``--hidden 10**9``).

Gate parameters (``--gate-arg KEY=VALUE``) are checked after parsing, when the gate's name is
known, by :func:`gate.params.check_gate_params`: against the gate class's ``_parameter_constraints`` when
it has them, else against the type of the parameter's default in its ``__init__`` plus the
name-based table :data:`gate.params.PARAMETER_CONSTRAINTS`.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Callable, NoReturn

from plumbing.errors import InputError

__all__ = [
    "FgoArgumentParser",
    "UsageError",
    "finite_float",
    "positive_float",
    "nonneg_float",
    "float_in",
    "probability",
    "positive_int",
    "nonneg_int",
    "finite_triplet",
    "int_in",
    "check_value",
]


class UsageError(SystemExit):
    """A bad command line (its one error line already printed); exit code 1.

    A ``SystemExit`` so that a console script exits 1 by itself; the ``main(argv)`` functions
    catch it and return 1, as they do for every other bad input.
    """


def _whole_words(formatter_class: type) -> type:
    """``formatter_class`` whose wrapped help lines break only between words: argparse's
    ``textwrap`` defaults cut at hyphens and inside long words ("forward-right-" / "down",
    "--truth-" / "format"), which a reader copying an option or a path cannot undo."""
    if formatter_class._split_lines is not argparse.HelpFormatter._split_lines:
        return formatter_class  # a raw formatter keeps its own lines

    class WholeWords(formatter_class):
        def _split_lines(self, text, width):
            import textwrap

            text = self._whitespace_matcher.sub(" ", text).strip()
            return textwrap.wrap(text, width, break_on_hyphens=False, break_long_words=False)

    WholeWords.__name__ = f"WholeWords{formatter_class.__name__}"
    return WholeWords


class FgoArgumentParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one ``fgo-xxx: error: <message>`` line, exit 1.

    Sub-command parsers made by ``add_subparsers`` are of the same class (argparse uses the
    parent's type), and their messages carry the top-level program name only (``fgo-convert``,
    not ``fgo-convert rinex``) so every error line starts the same way. Help text wraps only
    between words (:func:`_whole_words`).
    """

    def __init__(self, *args, formatter_class: type = argparse.HelpFormatter, **kwargs) -> None:
        super().__init__(*args, formatter_class=_whole_words(formatter_class), **kwargs)

    def error(self, message: str) -> NoReturn:
        prog = (self.prog or "fgo").split()[0]
        text = " ".join(str(message).split())  # one line, whatever argparse composed
        sys.stderr.write(f"{prog}: error: {text} (see {prog} --help)\n")
        raise UsageError(1)


def _number(text: str, conv: Callable[[str], float | int], what: str) -> float | int:
    try:
        value = conv(str(text).strip())
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def finite_float(text: str) -> float:
    """Any finite real number (``nan`` and ``inf`` rejected)."""
    return float(_number(text, float, "a number"))


def float_in(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
             hi_open: bool = False) -> Callable[[str], float]:
    """A ``type=`` for a finite float in the interval given (``None``: unbounded on that side)."""
    left = "-inf" if lo is None else f"{lo:g}"
    right = "inf" if hi is None else f"{hi:g}"
    interval = f"{'(' if lo_open or lo is None else '['}{left}, {right}{')' if hi_open or hi is None else ']'}"

    def conv(text: str) -> float:
        v = finite_float(text)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise argparse.ArgumentTypeError(f"must be in {interval}, got {text!r}")
        if hi is not None and (v > hi or (hi_open and v == hi)):
            raise argparse.ArgumentTypeError(f"must be in {interval}, got {text!r}")
        return v

    conv.__name__ = f"float in {interval}"
    return conv


def positive_float(text: str) -> float:
    """A finite float > 0."""
    v = finite_float(text)
    if v <= 0.0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return v


def nonneg_float(text: str) -> float:
    """A finite float >= 0."""
    v = finite_float(text)
    if v < 0.0:
        raise argparse.ArgumentTypeError(f"must be a number >= 0, got {text!r}")
    return v


def nonneg_float_or_auto(text: str) -> float | None:
    """A finite float >= 0, or ``auto`` (None: the program chooses)."""
    return None if text.strip().lower() == "auto" else nonneg_float(text)


#: probability in the open interval (0, 1) (a false-alarm rate, a validation share)
probability = float_in(0.0, 1.0, lo_open=True, hi_open=True)


def int_in(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """A ``type=`` for an integer in [lo, hi] (``None``: unbounded on that side)."""

    def conv(text: str) -> int:
        v = int(_number(text, int, "an integer"))
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
            raise argparse.ArgumentTypeError(f"must be an integer in {rng}, got {text!r}")
        return v

    conv.__name__ = "integer"
    return conv


def positive_int(text: str) -> int:
    """An integer >= 1."""
    return int_in(1)(text)


def nonneg_int(text: str) -> int:
    """An integer >= 0."""
    return int_in(0)(text)


def finite_triplet(text: str) -> str:
    """``"X,Y,Z"`` with three finite numbers; returns the text (parsed later where it is used)."""
    parts = str(text).split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}")
    for part in parts:
        finite_float(part)
    return str(text)


# --------------------------------------------------------------------------- gate parameters

#: constraints of gate parameters by name: (kind, lo, hi, lo_open, hi_open); kind is
#: "float", "int", "bool" or "str". Used when a gate class has no ``_parameter_constraints``.
def check_value(key: str, value: object, constraint: tuple) -> object:
    """``value`` (already parsed by :func:`plumbing.cli_support.parse_value`) checked against
    ``constraint`` = (kind, lo, hi, lo_open, hi_open); returns it converted, or raises InputError."""
    kind, lo, hi, lo_open, hi_open = (tuple(constraint) + (None, None, False, False))[:5]
    if kind == "bool":
        if not isinstance(value, bool):
            raise InputError(f"--gate-arg {key}: expected true or false, got {value!r}")
        return value
    if kind == "str":
        return str(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"--gate-arg {key}: expected a number, got {value!r}")
    if kind == "int":
        if isinstance(value, float) and not value.is_integer():
            raise InputError(f"--gate-arg {key}: expected an integer, got {value!r}")
        value = int(value)
    else:
        value = float(value)
        if not math.isfinite(value):
            raise InputError(f"--gate-arg {key}: expected a finite number, got {value!r}")
    if (lo is not None and (value < lo or (lo_open and value == lo))) or \
            (hi is not None and (value > hi or (hi_open and value == hi))):
        interval = (f"{'(' if lo_open or lo is None else '['}{'-inf' if lo is None else lo}, "
                    f"{'inf' if hi is None else hi}{')' if hi_open or hi is None else ']'}")
        raise InputError(f"--gate-arg {key}: must be in {interval}, got {value!r}")
    return value
