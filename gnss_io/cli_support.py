"""What every ``fgo-*`` entry point shares: logging setup and turning errors into one line.

Entry points call :func:`run_cli` with a function that does the work; a domain error
(:class:`~gnss_io.errors.FgoError`) becomes ``fgo-xxx: error: <message>`` and exit code 1,
anything unexpected becomes one line and exit code 2 (``--debug`` shows the traceback).
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Callable

from gnss_io.errors import FgoError, InputError, OutputExistsError

__all__ = ["run_cli", "prepare_output_dir", "parse_triplet", "parse_value"]

logger = logging.getLogger("fgo")


def run_cli(prog: str, work: Callable[[], None], *, debug: bool = False, verbose: bool = False) -> int:
    """Run ``work``; return the process exit code."""
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format=f"{prog}: %(levelname)s: %(message)s")
    try:
        work()
    except FgoError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:  # a bug, not bad input: still one line unless asked
        if debug or os.environ.get("FGO_DEBUG") == "1":
            raise
        print(f"{prog}: internal error: {type(err).__name__}: {err} (rerun with --debug for details)",
              file=sys.stderr)
        return 2
    return 0


def prepare_output_dir(out_dir: Path, products: list[str], *, force: bool) -> Path:
    """Create ``out_dir`` if needed; refuse (unless ``force``) when any product file exists."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: exists and is not a folder")
    existing = [p for p in products if (out_dir / p).exists()]
    if existing and not force:
        raise OutputExistsError(f"{out_dir}: would overwrite {', '.join(existing)} (use --force)")
    out_dir.mkdir(parents=True, exist_ok=True)
    return out_dir


def parse_triplet(text: str, what: str) -> tuple[float, float, float]:
    """``"1,2,3"`` -> (1.0, 2.0, 3.0); InputError naming ``what`` otherwise."""
    try:
        parts = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{what}: expected three comma-separated numbers, got {text!r}") from None
    if len(parts) != 3:
        raise InputError(f"{what}: expected three comma-separated numbers, got {text!r}")
    return parts  # type: ignore[return-value]


def parse_value(text: str) -> object:
    """A ``KEY=VALUE`` option's value: ``"3"`` -> 3, ``"1e-4"`` -> 0.0001, ``"true"`` -> True,
    anything else the text itself."""
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    return text
