"""RINEX observation reading: the vectorised reader next to the georinex-based one and RTKLIB.

Run from the repository root::

    python -m benchmarks.bench_rinex_read [--repeat 3] [--georinex-epochs 30] [--json out/bench_rinex_read.json]

For the Hong Kong static F9P file (RINEX 3.02, G/R/E/J/C), the Berlin drive (RINEX 2.11) and
the walk's UBX log written as RINEX 3.04 (:func:`gnss_io.rinex_export.write_rinex3_obs`) it
prints, in one run, epochs/s of

* ``read_rinex_obs`` (this toolkit's reader; best of ``--repeat``);
* ``read_rinex_obs_georinex`` (the reader it replaced; one run). georinex reads RINEX 3 at well
  under 10 epochs/s, so by default it reads a copy of the first ``--georinex-epochs`` epochs
  (``--georinex-epochs 0``: the whole file, minutes for HK); the new reader is timed on the
  same cut as well, so the ratio compares like with like;
* RTKLIB 2.4.3's ``readrnx`` + ``sortobs`` (C, via pyrtklib, if installed; best of ``--repeat``);

and the whole ``fgo-convert rinex`` of HK (GPS/GLONASS/QZSS nav files; read + MCAP write) with
its parts: observation reading, navigation reading, :func:`gnss_io.log.write_log`.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from gnss_io.readers.rinex_obs import read_rinex_obs, read_rinex_obs_georinex  # noqa: E402
from tests.conftest import shared_data_dir  # noqa: E402

HK = "hk_tst_static_2020"
HK_OBS = f"{HK}/2020_06_03_TST_03.obs"
HK_NAV = [f"{HK}/hksc155d.20n", f"{HK}/hksc155d.20g", f"{HK}/hksc155d.20l"]
BERLIN_OBS = "berlin_potsdamer_platz/Berlin_Potsdamer_Platz.obs"


def _best_s(fn: Callable[[], object], repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _cut(path: Path, n_epochs: int, out: Path) -> Path:
    """Copy of ``path`` up to its ``n_epochs``-th epoch (RINEX 2 or 3 epoch lines)."""
    text = path.read_bytes()
    v2_epoch = rb"\n [ \d]\d [ \d]\d [ \d]\d [ \d]\d [ \d]\d [ \d]\d\.\d{7}  [01]"
    pattern = v2_epoch if text[:9].strip().startswith(b"2") else rb"\n>"
    starts = [m.start() for m in re.finditer(pattern, text)]
    if n_epochs <= 0 or len(starts) <= n_epochs:
        return path
    out.write_bytes(text[: starts[n_epochs] + 1])
    return out


def _rtklib_read_s(path: Path, repeat: int) -> float | None:
    try:
        import pyrtklib as p
    except ImportError:
        return None

    def run() -> None:
        obs, nav, sta = p.obs_t(), p.nav_t(), p.sta_t()
        if p.readrnx(str(path), 1, "", obs, nav, sta) <= 0:
            raise RuntimeError(f"RTKLIB could not read {path}")
        p.sortobs(obs)

    return _best_s(run, repeat)


def _walk_export(shared: Path, out: Path) -> Path:
    from gnss_io.readers.ubx import read_ubx
    from gnss_io.rinex_export import write_rinex3_obs

    write_rinex3_obs(out, read_ubx(shared / "walk_0827/gnss_1730.ubx").obs, force=True)
    return out


def _convert_hk(shared: Path, tmp: Path, repeat: int) -> dict[str, float]:
    from gnss_io.cli import convert_main
    from gnss_io.convert import glonass_slots
    from gnss_io.log import write_log
    from gnss_io.readers.rinex_nav import read_rinex_nav

    obs_path, navs = shared / HK_OBS, [shared / p for p in HK_NAV]
    n_epochs = read_rinex_obs(obs_path).n_epochs
    out = tmp / "hk.mcap"

    def cli() -> None:
        with contextlib.redirect_stderr(io.StringIO()):  # its one-line summary per run
            rc = convert_main(["rinex", str(obs_path), *map(str, navs), "-o", str(out), "--force"])
        if rc != 0:
            raise RuntimeError("fgo-convert failed")

    t_cli = _best_s(cli, repeat)
    eph, _ = read_rinex_nav(navs)
    t_nav = _best_s(lambda: read_rinex_nav(navs), repeat)
    slots = glonass_slots(eph)
    t_obs = _best_s(lambda: read_rinex_obs(obs_path, glonass_slots=slots), repeat)
    from gnss_io.convert import from_rinex

    log = from_rinex(obs_path, navs)
    t_write = _best_s(lambda: write_log(tmp / "hk_w.mcap", log, force=True), repeat)
    return {"epochs": n_epochs, "fgo_convert_s": t_cli, "read_obs_s": t_obs, "read_nav_s": t_nav,
            "write_log_s": t_write}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--georinex-epochs", type=int, default=30,
                    help="epochs georinex reads of each RINEX 3 file (0: all; Berlin's RINEX 2 is read whole)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    shared = shared_data_dir()
    rows = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        files = [("HK RINEX 3.02", shared / HK_OBS), ("Berlin RINEX 2.11", shared / BERLIN_OBS),
                 ("walk RINEX 3.04 export", _walk_export(shared, tmp / "walk.rnx"))]
        for name, path in files:
            full = read_rinex_obs(path)
            t_new = _best_s(lambda: read_rinex_obs(path), args.repeat)
            t_rtk = _rtklib_read_s(path, args.repeat)
            is_v2 = path.read_bytes()[:9].strip().startswith(b"2")
            ref_path = path if is_v2 else _cut(path, args.georinex_epochs, tmp / f"cut_{path.name}")
            cut = read_rinex_obs(ref_path)
            t_new_cut = _best_s(lambda: read_rinex_obs(ref_path), args.repeat)
            t0 = time.perf_counter()
            ref = read_rinex_obs_georinex(ref_path)
            t_old = time.perf_counter() - t0
            same = (ref.n_obs == cut.n_obs and np.array_equal(ref.pr_m, cut.pr_m)
                    and np.array_equal(ref.cp_cyc, cut.cp_cyc, equal_nan=True))
            rows.append({"file": name, "epochs": full.n_epochs, "obs": full.n_obs,
                         "new_eps": full.n_epochs / t_new, "new_s": t_new,
                         "rtklib_eps": full.n_epochs / t_rtk if t_rtk else None,
                         "ref_epochs": cut.n_epochs, "new_cut_eps": cut.n_epochs / t_new_cut,
                         "georinex_cut_eps": cut.n_epochs / t_old, "speedup": t_old / t_new_cut,
                         "identical_to_georinex": bool(same)})
        conv = _convert_hk(shared, tmp, args.repeat)

    print(f"\nRINEX observation reading (epochs/s; new and RTKLIB best of {args.repeat}, georinex one run)")
    head = (f"{'file':24} {'epochs':>6} {'obs':>7} {'new':>8} {'RTKLIB':>8} | {'cut':>5} "
            f"{'new(cut)':>9} {'georinex':>9} {'x':>6} {'same':>5}")
    print(head)
    print("-" * len(head))
    for r in rows:
        rtk = f"{r['rtklib_eps']:8.0f}" if r["rtklib_eps"] else f"{'n/a':>8}"
        print(f"{r['file']:24} {r['epochs']:6d} {r['obs']:7d} {r['new_eps']:8.0f} {rtk} | {r['ref_epochs']:5d} "
              f"{r['new_cut_eps']:9.0f} {r['georinex_cut_eps']:9.1f} {r['speedup']:6.0f} "
              f"{'yes' if r['identical_to_georinex'] else 'NO':>5}")
    e = conv["epochs"]
    print(f"\nfgo-convert rinex HK ({e} epochs, nav {' '.join(Path(p).name for p in HK_NAV)}), best of {args.repeat}:")
    print(f"  whole CLI        {conv['fgo_convert_s']:6.3f} s  {e / conv['fgo_convert_s']:7.0f} epochs/s")
    print(f"  read obs         {conv['read_obs_s']:6.3f} s  {e / conv['read_obs_s']:7.0f} epochs/s")
    print(f"  read nav         {conv['read_nav_s']:6.3f} s")
    print(f"  write_log (MCAP) {conv['write_log_s']:6.3f} s  {e / conv['write_log_s']:7.0f} epochs/s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"read": rows, "convert_hk": conv}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
