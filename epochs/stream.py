"""The epoch stream: one stage from a log to gate-ready epochs, for running, training, evaluation
and labelling.

:func:`epoch_stream` turns a :class:`~gnss_io.types.GnssLog` into an :class:`EpochStream`, once
per log, vectorised over all its observations:

1. the single-point solution of every epoch (:func:`gnss_io.spp.solve_spp`, with the log's
   precise products if it has them, else its broadcast ephemerides: :func:`gnss_io.precise.orbit_source`):
   satellite states, elevation/azimuth, atmosphere, corrected pseudoranges, LS residuals;
2. the candidates, the observations a gate is asked about: each satellite's primary signal with a
   valid orbit, of a constellation with a receiver clock, with a finite corrected pseudorange and,
   where the epoch's fix solved, above the elevation mask (an epoch without a fix has no
   trustworthy geometry: the smoother re-evaluates it at its prediction,
   :meth:`EpochStream.at_position`, and applies the mask there);
3. per candidate: the receiver-clock constellation (:data:`gnss_io.obs_model.CLOCK_OF_SYSTEM`),
   the noise (pseudorange and Doppler range-rate sigmas, :class:`gnss_io.obs_model.SigmaRule`),
   and the NLOS label (:func:`epochs.labels.align_labels`, one rule);
4. :meth:`EpochStream.gate_epoch`: the gate's view of one epoch, views into the flat ``(M,)``
   candidate arrays (no copies).

One rule for running and training, so that a learned gate sees at run time exactly the features,
labels and candidates of its training rows (``tests/test_epoch_stream.py``):

- the feature rows (:attr:`EpochStream.feature_row`) are the candidates of the epochs whose
  single-point fix solved and whose time is later than every earlier epoch's (:attr:`EpochStream.epoch_new_time`;
  the smoother skips a repeated or backward time, so no gate sees such an epoch);
- a feature window (:class:`gate.features.EpochFeatureBuilder`) holds only epochs whose fix solved:
  the geometry of an epoch without one exists only at the smoother's prediction, which training
  cannot know. Such an epoch is still a gate's current epoch, at the prediction's geometry.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numpy as np
import pymap3d
from numpy.typing import NDArray

from epochs.labels import LABEL_TOLERANCE_S, align_labels
from epochs.types import GateEpoch
from gnss_io.corrections import elevation_azimuth_rad
from gnss_io.obs_model import SigmaRule, clock_system, corrected_pseudorange_m
from gnss_io.precise import orbit_source
from gnss_io.orbits import SatelliteSource
from gnss_io.spp import SppConfig, SppLayout, SppSolution, atmosphere_delays_m, solve_spp, spp_layout
from gnss_io.types import SPEED_OF_LIGHT_MPS, GnssLog, KlobucharParams, ObservationTable, concat_starts
from plumbing.errors import InputError

__all__ = ["StreamConfig", "EpochStream", "epoch_stream", "epoch_stream_part", "concat_streams", "stream_spp_config"]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class StreamConfig:
    """Settings of :func:`epoch_stream`.

    elevation_mask_deg : candidates of a solved epoch below this elevation are dropped, deg.
    label_tolerance_s : largest time difference between a label and its observation, s.
    pr_noise : sigma rule of pseudoranges (m); doppler_noise : of Doppler range rates (m/s).
    The defaults are the smoother's (:class:`fgo.noise.ObservationNoise`).
    """

    elevation_mask_deg: float = 10.0
    label_tolerance_s: float = LABEL_TOLERANCE_S
    pr_noise: SigmaRule = field(default_factory=lambda: SigmaRule(zenith=3.0, floor=0.7))
    doppler_noise: SigmaRule = field(default_factory=lambda: SigmaRule(zenith=0.1, floor=0.05))

    def __post_init__(self) -> None:
        if not float(self.label_tolerance_s) >= 0:
            raise InputError(f"label tolerance must be >= 0 s, got {self.label_tolerance_s}")


@dataclass(frozen=True)
class EpochStream:
    """A log's gate-ready epochs: per-epoch ``(E,)`` and flat per-candidate ``(M,)`` arrays.

    Per epoch: ``epoch_t_gps_s`` (GPS s), ``epoch_solved`` (the single-point fix solved),
    ``epoch_new_time`` (later than every earlier epoch), ``start`` ``(E + 1,)`` (the candidates
    of epoch ``i`` are ``start[i]:start[i + 1]``).

    Per candidate, in log order: ``row`` (row in the log's ObservationTable), ``epoch``,
    ``t_gps_s``, ``sat_id``, ``signal``, ``clock_system`` (``J`` uses ``G``), ``wavelength_m``,
    ``pr_m`` (as measured), ``iono_m``, ``tropo_m``, ``pr_corrected_m`` (ρ + c·dt_sat − I − T),
    ``sat_p_ecef_m`` / ``sat_v_ecef_mps`` (M, 3) at transmit time (ECEF, m, m/s), ``sat_clk_s``,
    ``sat_clk_drift_sps``, ``el_rad`` / ``az_rad`` (at the single-point fix; meaningless where
    the epoch did not solve), ``pr_sigma_m``, ``doppler_sigma_mps``, ``ls_residual_m`` (NaN where
    the fix did not use the row), ``nlos`` (int8 1/0/−1) and ``label_pr_error_m`` (m, NaN
    unknown), both None when the log has no labels, ``feature_row`` (a training row, see the
    module docstring). ``table``: the candidate rows as an ObservationTable (same epochs).
    """

    config: StreamConfig
    spp_config: SppConfig
    sol: SppSolution
    iono: KlobucharParams | None
    table: ObservationTable
    epoch_t_gps_s: FloatArray
    epoch_solved: NDArray[np.bool_]
    epoch_new_time: NDArray[np.bool_]
    start: NDArray[np.int64]
    row: NDArray[np.int64]
    epoch: NDArray[np.int64]
    t_gps_s: FloatArray
    sat_id: NDArray[np.str_]
    signal: NDArray[np.str_]
    clock_system: NDArray[np.str_]
    wavelength_m: FloatArray
    pr_m: FloatArray
    iono_m: FloatArray
    tropo_m: FloatArray
    pr_corrected_m: FloatArray
    sat_p_ecef_m: FloatArray
    sat_v_ecef_mps: FloatArray
    sat_clk_s: FloatArray
    sat_clk_drift_sps: FloatArray
    el_rad: FloatArray
    az_rad: FloatArray
    pr_sigma_m: FloatArray
    doppler_sigma_mps: FloatArray
    ls_residual_m: FloatArray
    feature_row: NDArray[np.bool_]
    nlos: NDArray[np.int8] | None
    label_pr_error_m: FloatArray | None

    @property
    def n_epochs(self) -> int:
        return int(self.epoch_t_gps_s.shape[0])

    @property
    def n_candidates(self) -> int:
        return int(self.row.shape[0])

    def slice(self, i: int) -> slice:
        """The candidates of epoch ``i`` in the flat arrays."""
        return slice(int(self.start[i]), int(self.start[i + 1]))

    def gate_epoch(self, i: int) -> GateEpoch:
        """The gate's view of epoch ``i``: views into the flat candidate arrays (no copies)."""
        s = self.slice(i)
        return GateEpoch(
            epoch=self.table.epoch(i), index=i, obs_row=self.row[s], clock_system=self.clock_system[s],
            sat_p_ecef_m=self.sat_p_ecef_m[s], sat_v_ecef_mps=self.sat_v_ecef_mps[s], sat_clk_s=self.sat_clk_s[s],
            sat_clk_drift_sps=self.sat_clk_drift_sps[s], el_rad=self.el_rad[s], az_rad=self.az_rad[s],
            pr_corrected_m=self.pr_corrected_m[s], pr_sigma_m=self.pr_sigma_m[s],
            ls_residual_m=self.ls_residual_m[s], spp_p_ecef_m=self.sol.p_ecef_m[i],
            nlos_label=None if self.nlos is None else self.nlos[s],
            label_pr_error_m=None if self.label_pr_error_m is None else self.label_pr_error_m[s],
        )

    def at_position(self, ge: GateEpoch, p_ecef_m: FloatArray) -> GateEpoch:
        """``ge`` with elevation, azimuth, atmosphere, corrected pseudorange and sigma evaluated at
        the receiver position ``p_ecef_m`` (3,) ECEF m (an epoch whose single-point fix did not
        solve, at the smoother's prediction); the same models as the single-point solution."""
        p = np.asarray(p_ecef_m, dtype=np.float64)
        el, az = elevation_azimuth_rad(rx_ecef_m=p, sat_ecef_m=ge.sat_p_ecef_m)
        lat, lon, h = pymap3d.ecef2geodetic(p[0], p[1], p[2], deg=False)
        iono_m, tropo_m = atmosphere_delays_m(lat, lon, h, el, az, ge.t_gps_s, ge.epoch.freq_hz, self.iono,
                                              self.spp_config)
        pr_corr = corrected_pseudorange_m(ge.epoch.pr_m, ge.sat_clk_s, iono_m, tropo_m)
        sigma = self.config.pr_noise(el, ge.cn0_dbhz, ge.epoch.pr_std_m)
        return replace(ge, el_rad=el, az_rad=az, pr_corrected_m=pr_corr, pr_sigma_m=sigma)


def epoch_stream(log: GnssLog, config: StreamConfig = StreamConfig(), *, spp_config: SppConfig | None = None,
                 name: str = "log") -> EpochStream:
    """The epoch stream of ``log`` (see the module docstring).

    ``spp_config`` : settings of the single-point solution (default: its defaults with the
    stream's elevation mask). ``name`` names the log in error messages.
    """
    spp_cfg = stream_spp_config(log, config, spp_config, name)
    return epoch_stream_part(log, config, 0, log.obs.n_epochs, spp_config=spp_cfg, source=orbit_source(log, name=name))


def stream_spp_config(log: GnssLog, config: StreamConfig, spp_config: SppConfig | None, name: str) -> SppConfig:
    """The single-point settings of ``log``'s stream (``spp_config``, or the defaults with the
    stream's elevation mask); InputError for a log without GNSS observations."""
    if log.obs.n_epochs == 0 or log.obs.n_obs == 0:
        raise InputError(f"{name}: no GNSS observations")
    return spp_config or SppConfig(elevation_mask_deg=config.elevation_mask_deg)


def epoch_stream_part(log: GnssLog, config: StreamConfig, a: int, b: int, *, spp_config: SppConfig,
                      source: SatelliteSource, layout: SppLayout | None = None) -> EpochStream:
    """The stream of epochs ``a`` to ``b - 1`` of ``log`` (epoch and row numbers the whole log's).

    With ``layout = spp_layout(log.obs, spp_config)`` (the default) its every number is the
    whole stream's for those epochs, so parts concatenated (:func:`concat_streams`) give the
    whole stream bit for bit (``tests/test_epoch_stream.py``): each epoch's single-point
    solution depends on its own data and the layout alone (:class:`gnss_io.spp.SppLayout`), and
    "later than every earlier epoch" looks at the epochs before ``a`` too.
    """
    whole = log.obs
    obs = whole.epochs(a, b)
    o0 = int(whole.epoch_start[a])
    sol = solve_spp(obs, source, log.iono, spp_config, layout=layout or spp_layout(whole, spp_config))
    ep = obs.epoch_index
    clock_sys = clock_system(obs.system)
    ok = (np.isfinite(sol.pr_corrected_m) & sol.sat_valid & np.isin(clock_sys, sol.systems)
          & np.all(np.isfinite(sol.sat_p_ecef_m), axis=1))
    with np.errstate(invalid="ignore"):
        ok &= ~sol.solved[ep] | (sol.el_rad >= np.deg2rad(config.elevation_mask_deg))
    row = np.flatnonzero(ok).astype(np.int64)
    epoch = ep[row]
    t = obs.epoch_t_gps_s
    before = np.max(whole.epoch_t_gps_s[:a]) if a > 0 else -np.inf
    earlier_max = np.concatenate([[before], np.maximum(before, np.maximum.accumulate(t))[:-1]]) if t.size else t
    new_time = t > earlier_max
    t_row = t[epoch]
    wavelength = SPEED_OF_LIGHT_MPS / obs.freq_hz[row]
    el = sol.el_rad[row]
    cn0 = obs.cn0_dbhz[row]
    nlos = err = None
    if log.labels is not None:
        nlos, err = align_labels(t_row, obs.sat_id[row], obs.signal[row], log.labels,
                                 tolerance_s=config.label_tolerance_s)
    return EpochStream(
        config=config, spp_config=spp_config, sol=sol, iono=log.iono, table=obs.select(ok), epoch_t_gps_s=t,
        epoch_solved=sol.solved, epoch_new_time=new_time,
        start=np.searchsorted(epoch, np.arange(obs.n_epochs + 1)).astype(np.int64), row=row + o0, epoch=epoch + a,
        t_gps_s=t_row, sat_id=obs.sat_id[row], signal=obs.signal[row], clock_system=clock_sys[row],
        wavelength_m=wavelength, pr_m=obs.pr_m[row], iono_m=sol.iono_m[row], tropo_m=sol.tropo_m[row],
        pr_corrected_m=sol.pr_corrected_m[row], sat_p_ecef_m=sol.sat_p_ecef_m[row],
        sat_v_ecef_mps=sol.sat_v_ecef_mps[row], sat_clk_s=sol.sat_clk_s[row],
        sat_clk_drift_sps=sol.sat_clk_drift_sps[row], el_rad=el, az_rad=sol.az_rad[row],
        pr_sigma_m=config.pr_noise(el, cn0, obs.pr_std_m[row]),
        doppler_sigma_mps=config.doppler_noise(el, cn0, wavelength * obs.doppler_std_hz[row]),
        ls_residual_m=sol.residual_m[row], feature_row=sol.solved[epoch] & new_time[epoch],
        nlos=nlos, label_pr_error_m=err,
    )


def concat_streams(parts: list[EpochStream]) -> EpochStream:
    """The stream of consecutive parts (:func:`epoch_stream_part`, in epoch order) as one."""
    if len(parts) == 1:
        return parts[0]
    first = parts[0]
    sol = SppSolution(**{f.name: first.sol.systems if f.name == "systems"
                         else np.concatenate([getattr(p.sol, f.name) for p in parts]) for f in fields(SppSolution)})
    start = concat_starts([p.start for p in parts], [p.n_candidates for p in parts])
    special = {"config", "spp_config", "sol", "iono", "table", "start"}
    cols = {}
    for f in fields(EpochStream):
        if f.name in special:
            continue
        values = [getattr(p, f.name) for p in parts]
        cols[f.name] = None if any(v is None for v in values) else np.concatenate(values)
    return EpochStream(config=first.config, spp_config=first.spp_config, sol=sol, iono=first.iono,
                       table=ObservationTable.concat([p.table for p in parts]), start=start, **cols)
