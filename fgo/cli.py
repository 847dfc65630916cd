"""The smoother's command-line options, shared by ``fgo-run`` (:mod:`evaluation.run_cli`) and
``fgo-compare`` (:mod:`evaluation.cli`): one definition of names, defaults and help, and one
conversion to an :class:`~fgo.config.FgoConfig`, so both commands build the same smoother.
"""

from __future__ import annotations

import argparse

from plumbing.cli_types import float_in, nonneg_float, nonneg_float_or_auto, positive_float
from plumbing.errors import InputError

__all__ = ["add_smoother_options", "smoother_config"]


def add_smoother_options(p) -> None:
    """The smoother's options, on ``fgo-run``'s parser and on ``fgo-compare``'s (an argparse parser
    or argument group). Choices are spelled out (importing the config enums loads GTSAM, seconds
    for ``--help``); :func:`smoother_config` turns them into the enums, and
    tests/test_cli_help.py checks that the two agree."""
    p.add_argument("--lag", type=positive_float, default=5.0, metavar="S", help="fixed-lag window, s (default %(default)s)")
    p.add_argument("--solver", choices=("incremental", "ifl", "batch"), default="incremental",
                   help="incremental: fixed-lag on ISAM2 (default); ifl: gtsam.IncrementalFixedLagSmoother; "
                        "batch: the same pass, then Levenberg-Marquardt over the whole graph")
    p.add_argument("--update-every", type=nonneg_float, default=1.0, metavar="S",
                   help="smoother update interval, s (0: every epoch; default %(default)s)")
    p.add_argument("--key-interval", type=nonneg_float_or_auto, default=None, metavar="S|auto",
                   help="with an IMU, new states at most every S seconds; epochs in between are carried onto "
                        "the last key state by the IMU (~2x faster at 10 Hz; 0: states at every epoch). "
                        "Default auto: 0.5 when the log declares a lever arm, else 0, because carried epochs "
                        "need the antenna's offset from the IMU (docs/fgo.md 'Key states')")
    p.add_argument("--robust", choices=("none", "huber", "cauchy"), default="none",
                   help="M-estimator on the GNSS factors (default %(default)s)")
    p.add_argument("--robust-k", type=positive_float, default=None, metavar="K",
                   help="kernel width in sigmas (default 1.345 Huber, 1.0 Cauchy)")
    p.add_argument("--weighting", choices=("model", "predicted"), default="model",
                   help="pseudorange sigma from the elevation/C/N0 model, or the gate's predicted error")
    p.add_argument("--pr-sigma", type=positive_float, default=3.0, metavar="M",
                   help="pseudorange sigma at zenith and high C/N0 when the receiver reports none, m "
                        "(default %(default)s; grows as 1/sin(el) and with low C/N0)")
    p.add_argument("--elevation-mask-deg", type=float_in(-90.0, 90.0, hi_open=True), default=10.0, metavar="DEG",
                   help="satellites below this elevation are not used (default %(default)s)")
    p.add_argument("--no-imu", action="store_true", help="ignore /imu (constant-velocity model)")
    p.add_argument("--no-odometry", action="store_true", help="ignore /odometry")
    p.add_argument("--no-doppler", action="store_true", help="do not use Doppler")
    p.add_argument("--static", action="store_true",
                   help="the receiver does not move: zero velocity and a held position (docs/fgo.md)")


def smoother_config(args: argparse.Namespace):
    """``(FgoConfig, settings)`` from the options of :func:`add_smoother_options`.

    ``settings`` is the dict of the options as given (``summary.json``'s ``settings``): the
    option spellings, not the enums.
    """
    from fgo.config import FgoConfig, SmootherConfig, SolverKind  # here: keeps --help fast
    from fgo.noise import ObservationNoise, RobustKernel, Weighting

    if args.lag <= 0:
        raise InputError(f"--lag: must be positive, got {args.lag}")
    if args.update_every < 0:
        raise InputError(f"--update-every: must be >= 0, got {args.update_every}")
    if args.pr_sigma <= 0:
        raise InputError(f"--pr-sigma: must be positive, got {args.pr_sigma}")
    robust = RobustKernel(args.robust)
    noise = ObservationNoise(robust=robust, robust_k=args.robust_k, weighting=Weighting(args.weighting),
                             elevation_mask_deg=args.elevation_mask_deg, pr_sigma_zenith_m=args.pr_sigma)
    if args.key_interval is not None and args.key_interval < 0:
        raise InputError(f"--key-interval: must be >= 0, got {args.key_interval}")
    smoother = SmootherConfig(lag_s=args.lag, solver=SolverKind(args.solver), update_every_s=args.update_every,
                              key_interval_s=args.key_interval)
    fgo = FgoConfig(smoother=smoother, obs=noise, use_imu=not args.no_imu, use_odometry=not args.no_odometry,
                    use_doppler=not args.no_doppler, static=args.static)
    settings = {"solver": args.solver, "lag_s": args.lag, "update_every_s": args.update_every,
                "key_interval_s": "auto" if args.key_interval is None else args.key_interval,
                "robust": args.robust, "robust_k": noise.kernel_width if robust is not RobustKernel.NONE else None,
                "weighting": args.weighting, "elevation_mask_deg": args.elevation_mask_deg,
                "pr_sigma_zenith_m": args.pr_sigma,
                "use_imu": not args.no_imu, "use_odometry": not args.no_odometry,
                "use_doppler": not args.no_doppler, "static": args.static}
    return fgo, settings
