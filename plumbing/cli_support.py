"""What every ``fgo-*`` entry point shares: signals, logging setup and turning errors into one line.

Entry points call :func:`install_signal_handlers` as the first statement of ``main`` (before
any heavy import, so a Ctrl-C while numpy or GTSAM load is handled too), then :func:`run_cli`
with a function that does the work; a domain error (:class:`~plumbing.errors.FgoError`)
becomes ``fgo-xxx: error: <message>`` and exit code 1, SIGINT/SIGTERM become
``fgo-xxx: interrupted`` and exit code 130/143 (temporaries removed on the way out by the
product writers, :mod:`plumbing.products`), anything unexpected becomes one line and exit
code 2 (``--debug`` shows the traceback).

This module imports only the standard library: it runs before everything else.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from typing import Any, Callable, Iterator

from plumbing.errors import FgoError, InputError, Interrupted

__all__ = ["cli_main", "run_cli", "install_signal_handlers", "deferred_signals", "parse_triplet", "parse_value"]


_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class _SignalState:
    """Process-wide: which command runs, whether ``run_cli`` is inside its ``try`` (then a
    signal raises :class:`Interrupted` so cleanup runs), and whether the line was printed."""

    prog: str = "fgo"
    active: bool = False
    raised: int | None = None
    printed: bool = False
    launched: bool = False          # started through a console script (_launch): keep the handlers
    previous: dict | None = None    # handlers before ours: restored when an in-process main() returns


def _print_interrupted() -> None:
    if not _SignalState.printed:
        _SignalState.printed = True
        try:
            print(f"{_SignalState.prog}: interrupted", file=sys.stderr, flush=True)
        except (OSError, ValueError):  # stderr closed (a pipe whose reader went away)
            pass


def _on_signal(signum: int, _frame: object) -> None:
    if _SignalState.active and _SignalState.raised is None:
        # First signal inside the work: unwind, so `finally`/`with` blocks remove temporaries.
        _SignalState.raised = signum
        raise Interrupted(signum)
    # Outside the work (argument parsing, interpreter shutdown) or a second signal while
    # unwinding: there is nothing of ours to clean up that the next run would not, so leave
    # at once rather than print a traceback from wherever Python happens to be.
    _print_interrupted()
    os._exit(128 + signum)


def install_signal_handlers(prog: str) -> None:
    """SIGINT/SIGTERM -> one ``prog: interrupted`` line, exit 130/143, never a traceback.

    Call as the first statement of an entry point's ``main`` (only the standard library is
    imported by then). Outside :func:`run_cli` the process exits at once; inside, the first
    signal raises :class:`~plumbing.errors.Interrupted` where the work is, so context
    managers remove their temporaries before ``run_cli`` prints the line.
    """
    _SignalState.prog = prog
    _SignalState.raised = None
    _SignalState.printed = False
    if threading.current_thread() is not threading.main_thread():
        return  # signal.signal works only in the main thread (e.g. a test calling main())
    if _SignalState.previous is None:
        _SignalState.previous = {s: signal.getsignal(s) for s in _SIGNALS}
    for s in _SIGNALS:
        if _SignalState.previous[s] is signal.SIG_IGN:
            continue  # ignored by whoever started us (nohup, a shell's background job): keep it so
        signal.signal(s, _on_signal)


def _restore_handlers() -> None:
    """After an in-process ``main()`` (a test, a notebook): give the caller its handlers back."""
    if _SignalState.launched or _SignalState.previous is None:
        return
    if threading.current_thread() is threading.main_thread():
        for s, h in _SignalState.previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
    _SignalState.previous = None


@contextlib.contextmanager
def deferred_signals() -> Iterator[None]:
    """Hold SIGINT/SIGTERM back for the duration of a short critical section.

    The product writers rename a finished set into place inside this block: a signal that
    arrives meanwhile is delivered (to whatever handler was installed before) right after,
    so a set is never left half renamed by a catchable signal. Only SIGKILL can cut the
    section; the journal in :mod:`plumbing.products` repairs that. A no-op outside the main
    thread (Python runs signal handlers only there).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    previous = {s: signal.getsignal(s) for s in _SIGNALS}

    def hold(signum: int, _frame: object) -> None:
        pending.append(signum)

    for s in _SIGNALS:
        signal.signal(s, hold)
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        if pending:
            signal.raise_signal(pending[0])


def _launch(prog: str, module: str, func: str) -> int:
    """Console-script entry: handlers first, then import the command (which may take seconds:
    numpy, GTSAM, torch), then run it. A signal during that import ends with one line."""
    _SignalState.launched = True
    install_signal_handlers(prog)
    import importlib

    code = getattr(importlib.import_module(module), func)()
    # The work is over (its outputs committed or removed): a signal during the interpreter's
    # teardown (seconds with torch and GTSAM loaded, after Python has reset its own handlers
    # to the default action) must not turn a finished run into a silent death by SIGINT.
    for s in _SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    return code


# Console scripts (pyproject ``[project.scripts]``) point here rather than at the commands'
# modules: the generated script imports its target before calling it, and the commands'
# modules import numpy and more at the top, so only an entry point in this stdlib-only
# module lets the handler be in place during those imports.
def fgo_convert() -> int:
    return _launch("fgo-convert", "gnss_io.cli", "convert_main")


def fgo_spp() -> int:
    return _launch("fgo-spp", "gnss_io.cli", "spp_main")


def fgo_sim() -> int:
    return _launch("fgo-sim", "gnss_io.sim.cli", "main")


def fgo_run() -> int:
    return _launch("fgo-run", "evaluation.run_cli", "main")


def fgo_train() -> int:
    return _launch("fgo-train", "gate.cli", "train_main")


def fgo_eval() -> int:
    return _launch("fgo-eval", "gate.cli", "eval_main")


def fgo_compare() -> int:
    return _launch("fgo-compare", "evaluation.cli", "compare_main")


def fgo_report() -> int:
    return _launch("fgo-report", "evaluation.cli", "report_main")


def fgo_export() -> int:
    return _launch("fgo-export", "evaluation.export_cli", "main")


def fgo_label() -> int:
    return _launch("fgo-label", "epochs.cli", "main")


def cli_main(prog: str, build_parser: Callable[[], Any], work: Callable[[Any], None],
             argv: list[str] | None = None) -> int:
    """The body of every ``fgo-*`` entry point: signal handlers first (a Ctrl-C while the
    command's imports load is one line too), then the options (a bad one: its one error line,
    exit 1), then ``work(args)`` through :func:`run_cli` (``--debug``/``--verbose`` from the
    options). ``build_parser`` returns the command's ``argparse`` parser."""
    install_signal_handlers(prog)
    from plumbing.cli_types import UsageError

    try:
        args = build_parser().parse_args(argv)
    except UsageError:  # a bad option: its one error line is printed
        return 1
    return run_cli(prog, lambda: work(args), debug=getattr(args, "debug", False),
                   verbose=getattr(args, "verbose", False))


def run_cli(prog: str, work: Callable[[], None], *, debug: bool = False, verbose: bool = False) -> int:
    """Run ``work``; return the process exit code."""
    import logging  # here, not at the top: this module runs before everything else, keep it light

    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format=f"{prog}: %(levelname)s: %(message)s")
    _SignalState.prog = prog
    _SignalState.raised = None
    _SignalState.printed = False
    try:
        _SignalState.active = True
        work()
    except Interrupted as sig:
        _SignalState.active = False
        _print_interrupted()
        return 128 + sig.signum
    except KeyboardInterrupt:  # SIGINT with Python's default handler (a caller that did not install ours)
        _SignalState.active = False
        _print_interrupted()
        return 130
    except Exception as err:
        _SignalState.active = False
        if _SignalState.raised is not None:
            # The signal's Interrupted was turned into another exception on its way up, e.g.
            # by a C extension's module initialisation (pybind11: "ImportError: initialization
            # failed"): still an interruption, not an error.
            _print_interrupted()
            return 128 + _SignalState.raised
        if isinstance(err, FgoError):
            print(f"{prog}: error: {err}", file=sys.stderr)
            return 1
        # A bug, not bad input: still one line unless asked.
        if debug or os.environ.get("FGO_DEBUG") == "1":
            raise
        print(f"{prog}: internal error: {type(err).__name__}: {err} (rerun with --debug for details)",
              file=sys.stderr)
        return 2
    finally:
        _SignalState.active = False
        _restore_handlers()
    return 0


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
