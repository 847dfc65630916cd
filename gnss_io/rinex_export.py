"""Write observations as a RINEX 3.04 observation file (e.g. UBX logs for RINEX-only tools).

The inverse of :mod:`gnss_io.readers.rinex_obs` for the columns RINEX carries: pseudorange
(``C``), carrier phase (``L``), Doppler (``D``) and C/N0 (``S``) per signal, with the
loss-of-lock indicator. Values are written with RINEX's fixed three decimals.
"""

from __future__ import annotations

from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

from plumbing.errors import InputError
from gnss_io.types import ObservationTable

__all__ = ["write_rinex3_obs"]

_GPS_EPOCH = datetime(1980, 1, 6)
_TYPES = ("C", "L", "D", "S")
_COLUMN_OF_TYPE = {"C": "pr_m", "L": "cp_cyc", "D": "doppler_hz", "S": "cn0_dbhz"}


def _label(content: str, label: str) -> str:
    return f"{content:<60.60}{label:<20}\n"


def _calendar(t_gps_s: float) -> datetime:
    return _GPS_EPOCH + timedelta(seconds=float(t_gps_s))


def write_rinex3_obs(path: Path, obs: ObservationTable, *, marker: str = "FGO", receiver: str = "",
                     approx_p_ecef_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
                     glonass_slots: dict[str, int] | None = None, force: bool = False) -> None:
    """Write ``obs`` (GPS time) to ``path`` as RINEX 3.04 mixed observations."""
    path = Path(path)
    if path.exists() and not force:
        raise InputError(f"{path}: exists (use --force to overwrite)")
    if obs.n_epochs == 0:
        raise InputError("no epochs to write")
    system = obs.system
    types_of: dict[str, list[str]] = {}
    for sys_letter in sorted(set(system.tolist())):
        sigs = sorted(set(obs.signal[system == sys_letter].tolist()))
        types_of[sys_letter] = [f"{t}{s}" for s in sigs for t in _TYPES]

    lines = [_label("     3.04           OBSERVATION DATA    M", "RINEX VERSION / TYPE"),
             _label(f"{'fgo-toolkit':<20}{'':<20}{datetime.utcnow():%Y%m%d %H%M%S} UTC", "PGM / RUN BY / DATE"),
             _label(marker, "MARKER NAME"), _label("", "OBSERVER / AGENCY"),
             _label(f"{'':<20}{receiver:<20.20}", "REC # / TYPE / VERS"), _label("", "ANT # / TYPE"),
             _label("".join(f"{v:14.4f}" for v in approx_p_ecef_m), "APPROX POSITION XYZ"),
             _label("".join(f"{0.0:14.4f}" for _ in range(3)), "ANTENNA: DELTA H/E/N")]
    for sys_letter, types in types_of.items():
        for i in range(0, len(types), 13):
            head = f"{sys_letter}  {len(types):3d}" if i == 0 else " " * 6
            lines.append(_label(head + "".join(f" {t}" for t in types[i:i + 13]), "SYS / # / OBS TYPES"))
    t0 = _calendar(obs.epoch_t_gps_s[0])
    sec = t0.second + t0.microsecond / 1e6
    lines.append(_label(f"{t0.year:6d}{t0.month:6d}{t0.day:6d}{t0.hour:6d}{t0.minute:6d}{sec:13.7f}     GPS",
                        "TIME OF FIRST OBS"))
    if glonass_slots:
        items = sorted(glonass_slots.items())
        for i in range(0, len(items), 8):
            head = f"{len(items):3d} " if i == 0 else "    "
            lines.append(_label(head + "".join(f"{s} {k:2d} " for s, k in items[i:i + 8]), "GLONASS SLOT / FRQ #"))
    lines.append(_label("", "END OF HEADER"))

    for i in range(obs.n_epochs):
        e = obs.epoch(i)
        t = _calendar(e.t_gps_s)
        sec = t.second + t.microsecond / 1e6
        sats = sorted(set(e.sat_id.tolist()))
        lines.append(f"> {t.year:4d} {t.month:02d} {t.day:02d} {t.hour:02d} {t.minute:02d}{sec:11.7f}  0{len(sats):3d}\n")
        for sat in sats:
            rows = np.flatnonzero(e.sat_id == sat)
            by_signal = {str(e.signal[r]): r for r in rows}
            fields = []
            for code in types_of[sat[0]]:
                r = by_signal.get(code[1:])
                if r is None:
                    fields.append(" " * 16)
                    continue
                v = getattr(e, _COLUMN_OF_TYPE[code[0]])[r]
                if not np.isfinite(v):
                    fields.append(" " * 16)
                    continue
                lli = int(e.lli[r]) if code[0] == "L" and e.lli[r] else 0
                fields.append(f"{v:14.3f}{lli if lli else ' '} ")
            lines.append(sat + "".join(fields).rstrip() + "\n")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("".join(lines))
    tmp.replace(path)
