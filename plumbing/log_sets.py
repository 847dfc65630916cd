"""The logs a many-log command runs on: paths, glob patterns and manifest files, in one list.

``fgo-compare``, ``fgo-eval`` and ``examples/train_models.py`` name their logs the same way:

- a path: that file (it must exist);
- a glob pattern (``*``, ``?``, ``[...]``; ``**`` matches folders recursively), quoted so the
  shell leaves it alone: the matching files in sorted order; no match is an error;
- ``--manifest FILE``: one path or pattern per line; blank lines and lines starting with ``#``
  are ignored; relative entries are relative to the manifest's folder.

The same file named twice (e.g. by a path and by a pattern) runs once, at its first place.
Every problem is one :class:`~plumbing.errors.InputError` line naming the entry.
"""

from __future__ import annotations

import glob
import re
from pathlib import Path
from typing import Iterable, Sequence

from plumbing.errors import InputError

__all__ = ["expand_logs", "read_manifest", "is_pattern", "log_names"]

_MAGIC = re.compile(r"[*?\[]")


def is_pattern(text: str) -> bool:
    """True when ``text`` holds a glob character (``*``, ``?`` or ``[``)."""
    return bool(_MAGIC.search(str(text)))


def read_manifest(path: Path) -> list[str]:
    """Entries of a manifest file (module docstring), relative ones joined to its folder."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such manifest file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: not a readable text manifest ({err})") from err
    if "\x00" in text:
        raise InputError(f"{path}: not a text manifest (binary content; give logs as arguments, manifests with --manifest)")
    entries = []
    for line in text.splitlines():
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        p = Path(s).expanduser()
        entries.append(str(p if p.is_absolute() else path.parent / p))
    if not entries:
        raise InputError(f"{path}: manifest lists no logs")
    return entries


def expand_logs(items: Iterable[str | Path], manifests: Sequence[Path] = (), *, what: str = "log") -> list[Path]:
    """Paths, patterns and manifests (module docstring) -> the log files, in order, each once.

    Raises InputError for a missing file, a pattern that matches no file, an unreadable or
    empty manifest, or an empty result.
    """
    entries: list[tuple[str, str]] = [(str(i), "") for i in items]
    for m in manifests:
        entries += [(e, f" (manifest {m})") for e in read_manifest(m)]
    out: list[Path] = []
    seen: set[Path] = set()
    for text, where in entries:
        if is_pattern(text):
            found = [Path(f) for f in sorted(glob.glob(text, recursive=True)) if Path(f).is_file()]
            if not found:
                raise InputError(f"{text}: no {what} file matches this pattern{where}")
        else:
            p = Path(text)
            if not p.is_file():
                raise InputError(f"{p}: no such {what} file{where}")
            found = [p]
        for p in found:
            key = p.resolve()
            if key not in seen:
                seen.add(key)
                out.append(p)
    if not out:
        raise InputError(f"no {what} files given")
    return out


def log_names(paths: Sequence[Path]) -> list[str]:
    """One output-folder name per log: its file stem (letters, digits, ``_-.``), prefixed by
    its folder's name where stems repeat, numbered where that still repeats."""
    def clean(s: str) -> str:
        return re.sub(r"[^A-Za-z0-9_.-]+", "_", s).strip("_") or "log"

    stems = [clean(Path(p).stem) for p in paths]
    names = [s if stems.count(s) == 1 else clean(f"{Path(p).parent.name}_{s}") for p, s in zip(paths, stems)]
    out: list[str] = []
    for n in names:
        k, cand = 2, n
        while cand in out:
            cand, k = f"{n}-{k}", k + 1
        out.append(cand)
    return out
