"""Protobuf schemas of the fgo MCAP log (version 1), built at run time.

The message definitions below are the single source of truth for the log format; the
prose version is ``docs/log_format.md``. Descriptors are built with ``descriptor_pb2`` so
no ``protoc`` step is needed, and ``mcap-protobuf-support`` embeds them in every file, so
Foxglove Studio, the Rerun viewer and any protobuf reader can decode a log without us.

Arrays are columnar inside a message (``repeated double pr_m``: one entry per signal),
because the pure-Python MCAP reader is dominated by per-message cost, not payload size.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

__all__ = ["SCHEMA_VERSION", "PACKAGE", "LogMessages", "messages"]

SCHEMA_VERSION = "1"
PACKAGE = "fgo.v1"

_F = descriptor_pb2.FieldDescriptorProto
_SCALARS = {
    "double": _F.TYPE_DOUBLE, "uint32": _F.TYPE_UINT32, "int32": _F.TYPE_INT32,
    "sint32": _F.TYPE_SINT32, "string": _F.TYPE_STRING, "bool": _F.TYPE_BOOL,
}

# message name -> list of (field name, type, repeated). Field numbers follow list order and
# must never be reused: append new fields at the end and bump SCHEMA_VERSION on a break.
_MESSAGES: dict[str, list[tuple[str, str, bool]]] = {
    "GnssEpoch": [
        ("gps_week", "uint32", False), ("gps_tow_s", "double", False),
        ("sat_id", "string", True), ("signal", "string", True), ("freq_hz", "double", True),
        ("pr_m", "double", True), ("cp_cyc", "double", True), ("doppler_hz", "double", True),
        ("cn0_dbhz", "double", True), ("pr_std_m", "double", True), ("cp_std_cyc", "double", True),
        ("doppler_std_hz", "double", True), ("lock_s", "double", True), ("lli", "uint32", True),
    ],
    "KeplerEphemeris": [
        ("sat_id", "string", False), ("toc_gps_s", "double", False), ("toe_gps_s", "double", False),
        ("af0_s", "double", False), ("af1_sps", "double", False), ("af2_sps2", "double", False),
        ("sqrt_a_sqrtm", "double", False), ("e", "double", False), ("i0_rad", "double", False),
        ("omega0_rad", "double", False), ("omega_rad", "double", False), ("m0_rad", "double", False),
        ("delta_n_radps", "double", False), ("idot_radps", "double", False),
        ("omega_dot_radps", "double", False), ("cuc_rad", "double", False), ("cus_rad", "double", False),
        ("crc_m", "double", False), ("crs_m", "double", False), ("cic_rad", "double", False),
        ("cis_rad", "double", False), ("tgd_s", "double", False), ("iode", "int32", False),
        ("health", "int32", False), ("ura_m", "double", False), ("fit_interval_s", "double", False),
    ],
    "GlonassEphemeris": [
        ("sat_id", "string", False), ("toe_gps_s", "double", False),
        ("p_ecef_m", "double", True), ("v_ecef_mps", "double", True), ("a_ecef_mps2", "double", True),
        ("clk_bias_s", "double", False), ("clk_rel_freq", "double", False),
        ("freq_slot", "sint32", False), ("health", "int32", False),
    ],
    "Ephemeris": [("kepler", "KeplerEphemeris", False), ("glonass", "GlonassEphemeris", False)],
    "Klobuchar": [("alpha", "double", True), ("beta", "double", True)],
    "ImuBatch": [
        ("t_gps_s", "double", True),
        ("f_body_x_mps2", "double", True), ("f_body_y_mps2", "double", True), ("f_body_z_mps2", "double", True),
        ("w_body_x_radps", "double", True), ("w_body_y_radps", "double", True), ("w_body_z_radps", "double", True),
    ],
    "Odometry": [("t_gps_s", "double", False), ("speed_mps", "double", False), ("yaw_rate_radps", "double", False)],
    "TruthState": [
        ("t_gps_s", "double", False), ("p_ecef_m", "double", True), ("v_ecef_mps", "double", True),
        ("q_enu_body_wxyz", "double", True),
    ],
    "NlosLabels": [
        ("gps_week", "uint32", False), ("gps_tow_s", "double", False),
        ("sat_id", "string", True), ("signal", "string", True), ("nlos", "sint32", True),
        ("pr_error_m", "double", True), ("source", "string", False),
    ],
    "PreciseOrbitEpoch": [
        ("gps_week", "uint32", False), ("gps_tow_s", "double", False), ("sat_id", "string", True),
        ("x_ecef_m", "double", True), ("y_ecef_m", "double", True), ("z_ecef_m", "double", True),
        ("clk_s", "double", True),
    ],
    "PreciseClockEpoch": [
        ("gps_week", "uint32", False), ("gps_tow_s", "double", False), ("sat_id", "string", True),
        ("clk_s", "double", True),
    ],
}
_ONEOF = {"Ephemeris": "record"}


@dataclass(frozen=True)
class LogMessages:
    """Generated protobuf classes of the log format, one attribute per message."""

    GnssEpoch: Any
    KeplerEphemeris: Any
    GlonassEphemeris: Any
    Ephemeris: Any
    Klobuchar: Any
    ImuBatch: Any
    Odometry: Any
    TruthState: Any
    NlosLabels: Any
    PreciseOrbitEpoch: Any
    PreciseClockEpoch: Any


@cache
def messages() -> LogMessages:
    """The generated message classes, e.g. ``messages().GnssEpoch``."""
    fdp = descriptor_pb2.FileDescriptorProto(name="fgo/v1/log.proto", package=PACKAGE, syntax="proto3")
    for name, spec in _MESSAGES.items():
        msg = fdp.message_type.add(name=name)
        if name in _ONEOF:
            msg.oneof_decl.add(name=_ONEOF[name])
        for number, (fname, ftype, repeated) in enumerate(spec, start=1):
            f = msg.field.add(name=fname, number=number,
                              label=_F.LABEL_REPEATED if repeated else _F.LABEL_OPTIONAL)
            if ftype in _SCALARS:
                f.type = _SCALARS[ftype]
            else:
                f.type = _F.TYPE_MESSAGE
                f.type_name = f".{PACKAGE}.{ftype}"
            if name in _ONEOF:
                f.oneof_index = 0
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return LogMessages(**{
        name: message_factory.GetMessageClass(pool.FindMessageTypeByName(f"{PACKAGE}.{name}"))
        for name in _MESSAGES
    })
