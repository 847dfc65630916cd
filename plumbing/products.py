"""Result files of the commands: the product-set writer and the CSV/JSON writers.

Every command that writes results goes through :class:`OutputSet`:

1. **Declare and check before the work.** ``outs.folder(DIR, names)`` / ``outs.file(PATH)``
   check that the outputs can be written (a folder is not a file, a file is not a folder,
   the parent exists or can be created, it is writable) and, without ``force``, that none of
   the declared products exists. Nothing is created: a run that fails on its input leaves
   no trace.
2. **Claim at write time.** ``with outs.writing():`` creates the missing folders (remembering
   which), takes an exclusive ``flock`` per output (the output folder itself; for a single
   file a ``.NAME.lock`` beside it, removed afterwards), repairs what a killed run left
   (below) and checks again that, without ``force``, nothing was written meanwhile. Two runs
   into one new output without ``--force``: exactly one succeeds, the other stops with
   :class:`~plumbing.errors.OutputExistsError` (one ``error:`` line). With ``--force`` the
   later run waits for the earlier one and then replaces its whole set.
3. **Write temporaries.** ``outs.path(final)`` names a temporary ``.NAME.<pid>.<random>.tmp.SUFFIX``
   in the final folder (same file system, so the rename is atomic; the final suffix is kept
   because matplotlib and numpy choose the format from it).
4. **Commit.** Every temporary is fsync'd; then a journal ``.fgo-commit.<pid>.<random>.json``
   listing (temporary -> final) and the declared products this run does not write (to be
   removed) is written, fsync'd and renamed into place — the commit point; then the renames,
   a directory fsync and the journal's removal. Catchable signals are held back during this
   short section (:func:`~plumbing.cli_support.deferred_signals`).

Why a journal and not a swap of folders: an output folder may hold the user's own files
(``--out .``, a ``--save`` next to other recordings), and Linux renames a folder over a
non-empty one only with ``renameat2(RENAME_EXCHANGE)``, which would also move those files.
With the journal a kill (SIGKILL: the only signal that can land inside the commit) leaves
either the complete old set plus stale temporaries (before the commit point) or a journal
whose temporaries are all complete; the next run into the folder (already in its first
check, when no one else holds the lock, and again under the lock at write time) rolls that
journal forward (:func:`recover_folder`) before anything else, so the set becomes the
complete new one, and deletes the stale temporaries of its own products. Each final path is
at every moment either the complete old or the complete new file (``rename(2)``).

On an exception or a signal before the commit the temporaries are removed, as are the
folders this run created if they are empty; nothing the user had is touched.

Test hook: ``FGO_FAULT_DELAY_S`` (seconds, default 0) sleeps before each temporary is handed
out and between the renames, so kill tests can land in every phase
(``tests/test_reliability_faults.py``, ``benchmarks/reliability_faults.py``).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import fnmatch
import json
import logging
import math
import os
import re
import secrets
import shutil
import time
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from plumbing.cli_support import deferred_signals
from plumbing.errors import InputError, OutputBusyError, OutputExistsError, OutputWriteError

__all__ = ["OutputSet", "recover_folder", "is_temporary", "TEMP_PATTERN", "JOURNAL_PATTERN", "STAGE_PATTERN",
           "write_columns_csv", "write_json"]

#: Temporaries: ``.NAME.<pid>.<random>.tmp[.SUFFIX]`` (group 1: the final file's name).
TEMP_PATTERN = re.compile(r"^\.(.+)\.(\d+)\.([0-9a-f]{12})\.tmp(\.[^.]+)?$")
#: Journals of a commit in progress: ``.fgo-commit.<pid>.<random>.json``.
JOURNAL_PATTERN = re.compile(r"^\.fgo-commit\.(\d+)\.([0-9a-f]{12})\.json$")
#: Staging folders of whole-folder writers: ``.fgo-stage.<pid>.<random>.tmp``.
STAGE_PATTERN = re.compile(r"^\.fgo-stage\.(\d+)\.([0-9a-f]{12})\.tmp$")
#: Write probes of the first check (created and removed at once): ``.fgo-probe.<pid>.<random>.tmp``.
PROBE_PATTERN = re.compile(r"^\.fgo-probe\.(\d+)\.([0-9a-f]{12})\.tmp$")
_JOURNAL_FORMAT = "fgo-commit-1"

logger = logging.getLogger(__name__)


def _fault_delay_s() -> float:
    try:
        return max(float(os.environ.get("FGO_FAULT_DELAY_S", "0")), 0.0)
    except ValueError:
        return 0.0


def is_temporary(name: str) -> bool:
    """True for a name this module gives to temporaries or journals."""
    return bool(TEMP_PATTERN.match(name) or JOURNAL_PATTERN.match(name) or STAGE_PATTERN.match(name)
                or PROBE_PATTERN.match(name))


def _temp_name(final: Path) -> Path:
    suffix = final.suffix if re.fullmatch(r"\.[^.]+", final.suffix or "") else ""
    return final.with_name(f".{final.name}.{os.getpid()}.{secrets.token_hex(6)}.tmp{suffix}")


def _fsync_path(path: Path, *, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    except OSError as err:  # some file systems refuse fsync on directories
        if not directory or err.errno not in (errno.EINVAL, errno.EBADF, errno.ENOTSUP):
            raise
    finally:
        os.close(fd)


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_writable_folder(folder: Path, what: str) -> None:
    base = _nearest_existing(folder)
    if not base.is_dir():
        raise InputError(f"{folder}: cannot create {what}: {base} is not a folder")
    _probe(base, folder, what)


def _probe(base: Path, target: Path, what: str) -> None:
    """Can we create files in ``base``? ``os.access`` says yes to root everywhere (and knows
    nothing of read-only mounts), so create and remove an empty probe file."""
    if not os.access(base, os.W_OK | os.X_OK):
        raise InputError(f"{target}: cannot write {what}: {base} is not writable")
    probe = base / f".fgo-probe.{os.getpid()}.{secrets.token_hex(6)}.tmp"
    try:
        fd = os.open(probe, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
    except OSError as err:
        raise InputError(f"{target}: cannot write {what} in {base}: {err.strerror}") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        probe.unlink()


def recover_folder(folder: Path) -> int:
    """Roll forward the journals that killed runs left in ``folder``; returns how many.

    A journal exists only after all its temporaries were complete and fsync'd, so
    finishing its renames yields the complete new set. Journals of a live process (another
    product set in the same folder, mid-commit) are left alone. Call with the folder's
    outputs locked (:meth:`OutputSet.writing` does).
    """
    folder = Path(folder)
    n = 0
    try:
        names = os.listdir(folder)
    except OSError:
        return 0
    for name in names:
        m = JOURNAL_PATTERN.match(name)
        if m is None or _pid_alive(int(m.group(1))):
            continue
        journal = folder / name
        try:
            doc = json.loads(journal.read_text())
            renames = [(folder / a, folder / b) for a, b in doc["renames"]]
            deletes = [folder / d for d in doc["deletes"]]
        except (OSError, ValueError, KeyError, TypeError):
            # Written to a temporary and renamed, so never torn; unreadable means not ours.
            continue
        for tmp, final in renames:
            if not tmp.exists():
                continue  # renamed already (before the kill, or by a concurrent repair)
            final.parent.mkdir(parents=True, exist_ok=True)
            with contextlib.suppress(FileNotFoundError):
                os.replace(tmp, final)
        for d in deletes:
            with contextlib.suppress(FileNotFoundError):
                d.unlink()
        journal.unlink(missing_ok=True)
        _fsync_path(folder, directory=True)
        logger.warning("%s: completed the output set of an interrupted run (pid %s)", folder, m.group(1))
        n += 1
    return n


def _repair_now(lock: "_Lock", folder: Path, names: set[str], own_folder: bool) -> None:
    """At the start of a run: if no one is writing, finish a killed run's commit and remove
    stale temporaries of these products now, so the check that follows sees whole sets."""
    try:
        if not lock.acquire(wait=False):
            return  # someone is writing: they repair it under the lock
    except OSError:
        return  # e.g. not allowed to create the lock file: the write will report it
    try:
        recover_folder(folder)
        _remove_stale(folder, names, stages=own_folder)
    finally:
        lock.release()


def _remove_stale(folder: Path, names: set[str], *, stages: bool) -> None:
    """Temporaries of the products ``names`` in ``folder`` left by killed runs (the caller holds
    their lock, so no live run writes them); other files, other products' temporaries:
    untouched. ``stages``: also staging folders of dead processes (``folder`` is an output
    folder whose lock the caller holds)."""
    try:
        entries = os.listdir(folder)
    except OSError:
        return
    for name in entries:
        m = TEMP_PATTERN.match(name)
        if m and m.group(1) in names and int(m.group(2)) != os.getpid():
            with contextlib.suppress(FileNotFoundError):
                (folder / name).unlink()
        m = STAGE_PATTERN.match(name)
        if m and stages and not _pid_alive(int(m.group(1))):
            shutil.rmtree(folder / name, ignore_errors=True)
        m = PROBE_PATTERN.match(name)
        if m and not _pid_alive(int(m.group(1))):
            with contextlib.suppress(FileNotFoundError):
                (folder / name).unlink()


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, another user's
        return True
    return True


class _Lock:
    """An exclusive ``flock`` on a folder (``lock_file=None``) or on a lock file, taken so that
    a path removed and re-created meanwhile (by the previous holder) is noticed and retried."""

    def __init__(self, target: Path, *, is_folder: bool):
        self.target = target
        self.is_folder = is_folder
        self.fd: int | None = None

    def acquire(self, *, wait: bool) -> bool:
        while True:
            if self.is_folder:
                fd = os.open(self.target, os.O_RDONLY | os.O_DIRECTORY)
            else:
                fd = os.open(self.target, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
            except BlockingIOError:
                os.close(fd)
                return False
            except BaseException:
                os.close(fd)
                raise
            try:
                same = os.stat(self.target).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self.fd = fd
                return True
            os.close(fd)  # the holder removed it before releasing: take the new one
            if self.is_folder and not self.target.exists():
                self.target.mkdir(parents=True, exist_ok=True)

    def release(self) -> None:
        if self.fd is None:
            return
        if not self.is_folder:
            with contextlib.suppress(FileNotFoundError):
                self.target.unlink()  # still locked: whoever opened it retries (see acquire)
        os.close(self.fd)
        self.fd = None


class OutputSet:
    """The products of one run, written to temporaries and committed together (module doc).

    Parameters
    ----------
    force : replace existing products (as a whole set); without it an existing product or a
        concurrent writer is an :class:`~plumbing.errors.OutputExistsError`.

    Examples
    --------
    >>> outs = OutputSet(force=False)                       # doctest: +SKIP
    >>> out = outs.folder(args.out, ["trajectory.csv", "summary.json"])
    >>> result = compute()                                  # may fail: nothing was created
    >>> with outs.writing():
    ...     write_json(outs.path(out / "summary.json"), result.summary)
    ...     write_trajectory_csv(outs.path(out / "trajectory.csv"), ...)
    """

    def __init__(self, *, force: bool):
        self.force = bool(force)
        self._folders: list[Path] = []          # output folders (lock = the folder)
        self._files: list[Path] = []            # single-file outputs (lock = .NAME.lock)
        self._finals: list[Path] = []           # every declared product, absolute
        self._temps: dict[Path, Path] = {}      # final -> temporary of this run
        self._created: list[Path] = []          # folders this run made (outermost first)
        self._locks: list[_Lock] = []
        self._stages: dict[Path, Path] = {}     # output folder -> its staging folder
        self._patterns: dict[Path, tuple[str, ...]] = {}  # output folder -> products named at write time
        self._committing = False
        self._open = False

    # ----------------------------------------------------------------- declaring
    def folder(self, out_dir: Path, names: Sequence[str], *, patterns: Sequence[str] = ()) -> Path:
        """Declare the products ``names`` (relative, may contain ``/``) in ``out_dir``; check them now.

        ``patterns`` (``fnmatch``, relative, e.g. ``"figures/report_*.png"``) declare products
        whose names are known only when written (through :meth:`staging`); existing matches
        count as existing products, and matches this run does not write are removed at the
        commit, so the folder holds one run's set.
        """
        out_dir = Path(out_dir)
        if out_dir.exists() and not out_dir.is_dir():
            raise InputError(f"{out_dir}: exists and is not a folder")
        _check_writable_folder(out_dir, "output folder")
        finals = [(out_dir / n).absolute() for n in names]
        if out_dir.is_dir() and os.access(out_dir, os.W_OK | os.X_OK):
            for sub in sorted({f.parent for f in finals} | {out_dir.absolute()}):
                if sub.is_dir():
                    _repair_now(_Lock(out_dir.absolute(), is_folder=True), sub,
                                {f.name for f in finals if f.parent == sub}, own_folder=sub == out_dir.absolute())
        for f in finals:
            if f.is_dir():
                raise InputError(f"{f}: is a folder, expected a product file")
        existing = [n for n, f in zip(names, finals) if f.exists()]
        existing += [str(p.relative_to(out_dir)) for pat in patterns for p in sorted(out_dir.glob(pat))
                     if p.is_file()] if out_dir.is_dir() else []
        if existing and not self.force:
            raise OutputExistsError(f"{out_dir}: would overwrite {', '.join(existing)} (use --force)")
        self._folders.append(out_dir.absolute())
        self._finals += finals
        self._patterns[out_dir.absolute()] = tuple(patterns)
        return out_dir

    def file(self, path: Path, *, what: str = "output", parents: bool = False) -> Path:
        """Declare a single output file (an MCAP log, an ``.rrd``, a model); check it now.

        Its folder must exist (a typo in a folder name should not create a tree), unless it
        lies in an output folder declared before with :meth:`folder` or ``parents`` is true
        (then it is made at write time, like an output folder).
        """
        path = Path(path)
        if path.is_dir():
            raise InputError(f"{path}: is a folder; the {what} needs a file name")
        parent = path.parent.absolute()
        if parent.is_dir() and os.access(parent, os.W_OK | os.X_OK):
            _repair_now(_Lock(parent / f".{path.name}.lock", is_folder=False), parent, {path.name}, own_folder=False)
        if path.exists() and not self.force:
            raise OutputExistsError(f"{path}: exists (use --force to overwrite)")
        in_declared = any(parent == f or f in parent.parents for f in self._folders)
        if in_declared or parents:  # e.g. --save OUT/run.rrd: made with the output folder at write time
            _check_writable_folder(parent, f"the folder of the {what}")
        elif not parent.is_dir():
            raise InputError(f"{path.parent}: folder for the {what} does not exist")
        else:
            _probe(parent, path, f"the {what}")
        self._files.append(path.absolute())
        self._finals.append(path.absolute())
        return path

    # ----------------------------------------------------------------- writing
    @contextlib.contextmanager
    def writing(self) -> Iterator["OutputSet"]:
        """Claim the outputs, let the caller write temporaries via :meth:`path`, commit on success.

        On any exception (or signal) inside the block: temporaries removed, created empty
        folders removed, the exception re-raised; the old products are untouched.
        """
        if self._open:
            raise RuntimeError("OutputSet.writing() is not re-entrant")
        self._open = True
        committed = False
        try:
            try:
                self._claim()
                yield self
                self._commit()
            except OSError as err:  # permissions, a read-only or full file system: one error line
                where = err.filename or (self._folders[0] if self._folders else self._files[0])
                raise OutputWriteError(f"{where}: could not write the outputs: {err.strerror or err}") from err
            committed = True
        finally:
            if not committed:
                self._abort()
            for lock in reversed(self._locks):
                lock.release()
            self._locks.clear()
            self._open = False

    def path(self, final: Path) -> Path:
        """The temporary to write ``final`` to (``final`` must be declared; inside :meth:`writing`)."""
        if not self._open:
            raise RuntimeError("OutputSet.path() outside OutputSet.writing()")
        final_abs = Path(final).absolute()
        if final_abs not in self._finals:
            raise RuntimeError(f"{final}: not a declared product of this run")
        if final_abs in self._temps:
            raise RuntimeError(f"{final}: written twice in one run")
        delay = _fault_delay_s()
        if delay:
            time.sleep(delay)
        tmp = _temp_name(final_abs)
        self._temps[final_abs] = tmp
        return tmp

    def staging(self, out_dir: Path) -> Path:
        """A fresh hidden folder ``.fgo-stage.<pid>.<random>.tmp`` inside the declared ``out_dir``
        for functions that write a whole folder of products under their final names
        (``fgo.summary.write_outputs``, ``evaluation.compare.write_comparison``); at the
        commit each declared product found there is renamed to ``out_dir/<name>``."""
        if not self._open:
            raise RuntimeError("OutputSet.staging() outside OutputSet.writing()")
        out_abs = Path(out_dir).absolute()
        if out_abs not in self._folders:
            raise RuntimeError(f"{out_dir}: not a declared output folder of this run")
        if out_abs in self._stages:
            return self._stages[out_abs]
        delay = _fault_delay_s()
        if delay:
            time.sleep(delay)
        stage = out_abs / f".fgo-stage.{os.getpid()}.{secrets.token_hex(6)}.tmp"
        stage.mkdir()
        self._stages[out_abs] = stage
        return stage

    def _collect_stages(self) -> None:
        for out_abs, stage in self._stages.items():
            found = {p for p in stage.rglob("*") if p.is_file()}
            for final in self._finals:
                try:
                    rel = final.relative_to(out_abs)
                except ValueError:
                    continue
                src = stage / rel
                if src in found:
                    if final in self._temps:
                        raise RuntimeError(f"{final}: written twice in one run")
                    self._temps[final] = src
                    found.discard(src)
            for src in sorted(found):
                rel = src.relative_to(stage)
                if any(fnmatch.fnmatchcase(rel.as_posix(), pat) for pat in self._patterns.get(out_abs, ())):
                    self._finals.append(out_abs / rel)
                    self._temps[out_abs / rel] = src
                    found.discard(src)
            if found:
                names = ", ".join(sorted(str(p.relative_to(stage)) for p in found))
                raise RuntimeError(f"{out_abs}: undeclared products written: {names}")

    def _remove_stages(self) -> None:
        for stage in self._stages.values():
            shutil.rmtree(stage, ignore_errors=True)
        self._stages.clear()

    def _make_folder(self, folder: Path) -> None:
        missing = []
        p = folder
        while not p.exists():
            missing.append(p)
            p = p.parent
        for d in reversed(missing):
            try:
                d.mkdir()
            except FileExistsError:
                continue  # a concurrent run made it: not ours to remove
            self._created.append(d)

    def _claim(self) -> None:
        for f in self._folders:
            self._make_folder(f)
        for final in self._finals:  # sub-folders (fgo-compare's <gate>/) exist before the lock check
            self._make_folder(final.parent)
        targets = [(_Lock(f, is_folder=True)) for f in sorted(set(self._folders))]
        targets += [_Lock(p.with_name(f".{p.name}.lock"), is_folder=False) for p in sorted(set(self._files))]
        for lock in targets:  # sorted: two --force runs never wait on each other in a cycle
            if not lock.acquire(wait=self.force):
                raise OutputBusyError(f"{lock.target if lock.is_folder else lock.target.with_name(lock.target.name[1:-5])}:"
                                      " another fgo run is writing this output (use --force to replace it afterwards)")
            self._locks.append(lock)
        for folder in sorted({f.parent for f in self._finals} | set(self._folders)):
            recover_folder(folder)
            self._remove_stale(folder)
        if not self.force:
            existing = [str(f) for f in self._finals if f.exists()]
            if existing:
                raise OutputExistsError(f"{existing[0]}: written meanwhile by another run"
                                        + (f" (and {len(existing) - 1} more)" if len(existing) > 1 else "")
                                        + " (use --force to overwrite)")

    def _remove_stale(self, folder: Path) -> None:
        _remove_stale(folder, {f.name for f in self._finals if f.parent == folder}, stages=folder in self._folders)

    def _commit(self) -> None:
        self._collect_stages()
        renames = []
        for final, tmp in self._temps.items():
            if not tmp.is_file():
                raise RuntimeError(f"{final}: the writer did not create its temporary {tmp.name}")
            _fsync_path(tmp)
            renames.append((tmp, final))
        deletes = [f for f in self._finals if f not in self._temps and f.exists()]
        for out_abs, pats in self._patterns.items():  # earlier runs' products named by a pattern
            deletes += [p.absolute() for pat in pats for p in sorted(out_abs.glob(pat))
                        if p.is_file() and p.absolute() not in self._temps and p.absolute() not in deletes]
        home = (self._folders[0] if self._folders else self._files[0].parent) if self._finals else None
        if home is None:
            return
        for _, final in renames:  # products named at write time may live in new sub-folders
            self._make_folder(final.parent)
        umask = os.umask(0)
        os.umask(umask)
        delay = _fault_delay_s()
        with deferred_signals():
            doc = {"format": _JOURNAL_FORMAT, "pid": os.getpid(),
                   "renames": [[os.path.relpath(t, home), os.path.relpath(f, home)] for t, f in renames],
                   "deletes": [os.path.relpath(d, home) for d in deletes]}
            journal = home / f".fgo-commit.{os.getpid()}.{secrets.token_hex(6)}.json"
            jtmp = _temp_name(journal)
            jtmp.write_text(json.dumps(doc))
            _fsync_path(jtmp)
            os.replace(jtmp, journal)  # the commit point
            self._committing = True  # from here a failure leaves journal + temporaries for recovery
            _fsync_path(home, directory=True)
            for i, (tmp, final) in enumerate(renames):
                if delay and i:
                    time.sleep(delay)
                with contextlib.suppress(OSError):  # writers such as mkstemp make 0600; products are ordinary files
                    if os.stat(tmp).st_mode & 0o777 == 0o600:
                        os.chmod(tmp, 0o666 & ~umask)
                os.replace(tmp, final)
            for d in deletes:
                with contextlib.suppress(FileNotFoundError):
                    d.unlink()
            for folder in sorted({f.parent for _, f in renames} | {d.parent for d in deletes}):
                _fsync_path(folder, directory=True)
            journal.unlink()
            _fsync_path(home, directory=True)
            self._committing = False
        self._temps.clear()
        self._remove_stages()

    def _abort(self) -> None:
        if self._committing:
            # Past the commit point (an OS error during the renames): the journal and the
            # complete temporaries stay, the next run into the folder finishes the set.
            self._committing = False
            self._temps.clear()
            self._stages.clear()
            self._created.clear()
            return
        for tmp in self._temps.values():
            with contextlib.suppress(OSError):
                tmp.unlink()
        self._temps.clear()
        self._remove_stages()
        for d in sorted(self._created, key=lambda p: len(p.parts), reverse=True):
            with contextlib.suppress(OSError):  # not empty: someone put something there; keep it
                d.rmdir()
        self._created.clear()



def write_columns_csv(path: Path, columns: Mapping[str, NDArray]) -> None:
    """Write equal-length columns as CSV; floats with enough digits for millimetres in ECEF."""
    names = list(columns)
    arrays = [np.asarray(columns[k]) for k in names]
    n = len(arrays[0]) if arrays else 0
    fmt_cols = []
    for a in arrays:
        if a.dtype.kind in "iub":
            fmt_cols.append(a.astype(np.int64).astype(str))
        elif a.dtype.kind == "f":
            # one format per value, chosen by its size (np.char.mod of both was 6x slower)
            fmt_cols.append(["" if not math.isfinite(x) else ("%.4f" % x if abs(x) > 1e5 else "%.10g" % x)
                             for x in a.tolist()])
        else:
            fmt_cols.append(a.astype(str))
    with open(path, "w") as f:
        f.write(",".join(names) + "\n")
        if n:
            f.write("\n".join(",".join(row) for row in zip(*fmt_cols)) + "\n")


def write_json(path: Path, data: Mapping[str, Any]) -> None:
    """JSON with NaN written as null (strict JSON readers reject NaN)."""
    def clean(v: Any) -> Any:
        if isinstance(v, float | np.floating):
            return None if not math.isfinite(float(v)) else float(v)
        if isinstance(v, np.integer):
            return int(v)
        if isinstance(v, np.bool_):
            return bool(v)
        if isinstance(v, Mapping):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        return v
    Path(path).write_text(json.dumps(clean(dict(data)), indent=2) + "\n")
