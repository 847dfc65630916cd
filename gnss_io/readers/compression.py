"""Compressed RINEX files -> plain RINEX bytes, for every RINEX reader.

Handled, in any nesting the archives use (``.crx.gz``, ``.20d.Z``, ``.rnx.bz2`` ...):

* gzip (``.gz``), Unix compress / LZW (``.Z``), bzip2 (``.bz2``) and single-member zip
  (``.zip``), recognised by their magic bytes;
* Hatanaka Compact RINEX (``.crx``, ``.##d``), recognised by ``COMPACT RINEX`` in its first
  header line and expanded by the ``hatanaka`` package's bundled ``crx2rnx`` (Hatanaka's own C
  program, the one RTKLIB and the IGS use) rather than by a re-implementation;
* plain text passes through unchanged.

The content decides; the name is only checked against it, so that a file called ``x.crx.gz``
that is neither gzip nor Compact RINEX is reported as what it is instead of being parsed as
text garbage (plain text under a compressed name is passed on, with a warning).
"""

from __future__ import annotations

import bz2
import gzip
import io
import logging
import re
import warnings
import zipfile
import zlib
from pathlib import Path

from plumbing.errors import InputError

__all__ = ["read_bytes", "decompress_bytes"]

logger = logging.getLogger(__name__)

_GZIP_MAGIC = b"\x1f\x8b"
_LZW_MAGIC = b"\x1f\x9d"
_BZ2_MAGIC = b"BZh"
_ZIP_MAGIC = b"PK\x03\x04"
# An archive inside an archive inside an archive is already unusual; more means a loop or a bomb.
_MAX_LAYERS = 4

_CONTAINER_SUFFIXES = {".gz": "gzip", ".z": "Unix compress (.Z)", ".bz2": "bzip2", ".zip": "zip"}
_HATANAKA_NAME = re.compile(r"\.(crx|\d\dd)$", re.IGNORECASE)


def read_bytes(path: Path) -> bytes:
    """The plain-text content of a (possibly compressed) RINEX file.

    Parameters
    ----------
    path : a RINEX file, plain or compressed (see the module docstring for the formats).

    Returns
    -------
    bytes
        The decompressed file content (the file's own bytes if it is not compressed).

    Raises
    ------
    InputError
        If the file is missing or empty, if a compressed layer is corrupt or truncated, or if
        the file's name promises a compression its content does not have.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(f"{path}: cannot be read ({err.strerror or err})") from None
    return decompress_bytes(data, name=path.name, label=str(path))


def decompress_bytes(data: bytes, *, name: str = "", label: str = "input") -> bytes:
    """Remove every compression layer of ``data`` (see :func:`read_bytes`).

    Parameters
    ----------
    data : file content.
    name : file name, used only to check the content against what its suffixes promise.
    label : how error messages refer to the input (usually the path).
    """
    if not data:
        raise InputError(f"{label}: empty file")
    expected = _expected_layers(name)
    seen: list[str] = []
    for _ in range(_MAX_LAYERS + 1):
        kind = _container_kind(data)
        if kind is None:
            break
        if len(seen) == _MAX_LAYERS:
            raise InputError(f"{label}: more than {_MAX_LAYERS} nested compression layers")
        data = _open_container(kind, data, label)
        seen.append(kind)
        if not data:
            raise InputError(f"{label}: the {kind} archive holds an empty file")
    if _is_compact_rinex(data):
        data = _crx2rnx(data, label)
        seen.append("Hatanaka")
    missing = [kind for kind in expected if kind not in seen]
    if missing:
        if _looks_like_text(data):
            # e.g. a download tool that already undid the gzip layer but kept the name; the
            # format's own reader judges the text
            logger.warning("%s: named as %s compressed but holds plain text; read as such", label, missing[0])
        else:
            raise InputError(f"{label}: the name says {missing[0]} compression but the content is not {missing[0]}")
    return data


def _looks_like_text(data: bytes) -> bool:
    head = data[:1024]
    return bool(head) and all(32 <= b < 127 or b in (9, 10, 13) for b in head)


def _expected_layers(name: str) -> list[str]:
    """Compressions the file name promises, outermost first (``x.crx.gz`` -> gzip, Hatanaka)."""
    out: list[str] = []
    rest = name
    while True:
        suffix = Path(rest).suffix.lower()
        if suffix in _CONTAINER_SUFFIXES:
            out.append(_CONTAINER_SUFFIXES[suffix])
            rest = rest[: -len(suffix)]
            continue
        break
    if _HATANAKA_NAME.search(rest):
        out.append("Hatanaka")
    return out


def _container_kind(data: bytes) -> str | None:
    if data.startswith(_GZIP_MAGIC):
        return "gzip"
    if data.startswith(_LZW_MAGIC):
        return "Unix compress (.Z)"
    if data.startswith(_BZ2_MAGIC):
        return "bzip2"
    if data.startswith(_ZIP_MAGIC):
        return "zip"
    return None


def _open_container(kind: str, data: bytes, label: str) -> bytes:
    try:
        if kind == "gzip":
            return gzip.decompress(data)
        if kind == "bzip2":
            return bz2.decompress(data)
        if kind == "zip":
            with zipfile.ZipFile(io.BytesIO(data)) as z:
                members = [m for m in z.infolist() if not m.is_dir()]
                if len(members) != 1:
                    raise InputError(f"{label}: a zip archive must hold exactly one file, it holds {len(members)}")
                return z.read(members[0])
        import ncompress  # LZW decoder in C; a dependency of the hatanaka package

        return ncompress.decompress(data)
    except InputError:
        raise
    except (OSError, EOFError, ValueError, zlib.error, zipfile.BadZipFile, RuntimeError) as err:
        raise InputError(f"{label}: corrupt or truncated {kind} data ({err})") from None


def _is_compact_rinex(data: bytes) -> bool:
    # CRINEX VERS / TYPE is the first header line: "1.0" / "3.0" in columns 1-20, then "COMPACT RINEX FORMAT"
    return b"COMPACT RINEX" in data[:80] and b"CRINEX VERS" in data[:80]


def _crx2rnx(data: bytes, label: str) -> bytes:
    import hatanaka

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            out = hatanaka.crx2rnx(data)
    except hatanaka.HatanakaException as err:
        text = " ".join(str(err).split())
        raise InputError(f"{label}: corrupt or truncated Hatanaka (Compact RINEX) data ({text})") from None
    # crx2rnx only *warns* about a broken epoch and carries on: that would be silent garbage here.
    problems = [" ".join(str(w.message).split()) for w in caught]
    if problems:
        raise InputError(f"{label}: corrupt Hatanaka (Compact RINEX) data ({problems[0]})")
    if not out:
        raise InputError(f"{label}: Hatanaka data decompress to nothing")
    return out
