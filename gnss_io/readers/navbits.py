"""Broadcast navigation messages from raw navigation-data words (as u-blox RXM-SFRBX delivers them).

Decoded here, each from its interface specification:

* GPS (and QZSS) LNAV, IS-GPS-200 §20.3: subframes 1–3 → :class:`~gnss_io.types.KeplerEphemeris`,
  subframe 4 page 18 → Klobuchar ionosphere and the GPS−UTC leap seconds. Parity is checked
  (Table 20-XIV) on every word.
* Galileo I/NAV, Galileo OS SIS ICD §4.3.5: word types 1–5 from E1-B (or E5b-I) nominal
  pages; each even/odd page pair is checked with its CRC-24Q.
* BeiDou D1 (MEO/IGSO), BDS-SIS-ICD-B1I §5.2: subframes 1–3; every word is checked with its
  BCH(15,11) code.

All reference times come out in GPS seconds since 1980-01-06: the time of week of each
ephemeris is placed in the week nearest to the receive time of the message (``t_ref_gps_s``,
from RXM-RAWX), which resolves the 10-bit GPS, 12-bit Galileo and 13-bit BeiDou week rollovers
and the half-week ambiguity of toe/toc at a week change in one step. BeiDou times are
BDT + 14 s (BDT week 0 starts at GPS week 1356, so seconds of week differ by exactly 14 s).
Galileo system time is aligned with GPS time (GST week = GPS week − 1024, same seconds of
week; the GGTO of a few ns is ignored).

Not decoded (not present in the recordings we hold): BeiDou D2 (GEO), GLONASS strings,
GPS CNAV, Galileo F/NAV, BeiDou B-CNAV1/2.
"""

from __future__ import annotations

import logging
import math
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Iterable, Sequence

from gnss_io.types import SECONDS_PER_WEEK, KeplerEphemeris, KlobucharParams

__all__ = [
    "NavFrame",
    "NavDecodeResult",
    "Bits",
    "LnavSubframe",
    "D1Subframe",
    "gps_lnav_subframe",
    "decode_gps_lnav_ephemeris",
    "decode_gps_iono_utc",
    "galileo_inav_word",
    "decode_galileo_inav_ephemeris",
    "beidou_d1_subframe",
    "decode_beidou_d1_ephemeris",
    "decode_nav_frames",
    "crc24q",
    "GPS_URA_M",
]

logger = logging.getLogger(__name__)

PI = math.pi  # semicircles -> radians: IS-GPS-200 fixes pi = 3.1415926535898; float pi differs < 1e-13
HALF_WEEK_S = SECONDS_PER_WEEK / 2.0

#: GPS/BeiDou URA index -> metres (IS-GPS-200 §20.3.3.3.1.3: upper bound of each class; 15 = no prediction).
GPS_URA_M = (2.4, 3.4, 4.85, 6.85, 9.65, 13.65, 24.0, 48.0, 96.0, 192.0, 384.0, 768.0, 1536.0, 3072.0,
             6144.0, float("nan"))


# --------------------------------------------------------------------------- bit access

@dataclass(frozen=True)
class Bits:
    """A message as one big-endian bit string: bit 0 is the first bit transmitted."""

    value: int
    n_bits: int

    def u(self, pos: int, length: int) -> int:
        """Unsigned field of ``length`` bits starting at bit ``pos``."""
        return (self.value >> (self.n_bits - pos - length)) & ((1 << length) - 1)

    def s(self, pos: int, length: int) -> int:
        """Two's-complement signed field."""
        v = self.u(pos, length)
        return v - (1 << length) if v >> (length - 1) else v

    def u2(self, pos1: int, len1: int, pos2: int, len2: int) -> int:
        """Unsigned field split into an MSB part and an LSB part."""
        return (self.u(pos1, len1) << len2) | self.u(pos2, len2)

    def s2(self, pos1: int, len1: int, pos2: int, len2: int) -> int:
        v = self.u2(pos1, len1, pos2, len2)
        n = len1 + len2
        return v - (1 << n) if v >> (n - 1) else v


def _concat(fields: Iterable[tuple[int, int]]) -> Bits:
    """Concatenate (value, n_bits) pieces into one :class:`Bits`."""
    v, n = 0, 0
    for value, length in fields:
        v = (v << length) | (value & ((1 << length) - 1))
        n += length
    return Bits(v, n)


def _wrap_half_week(dt_s: float) -> float:
    """Bring a time-of-week difference into [−half week, +half week)."""
    return (dt_s + HALF_WEEK_S) % SECONDS_PER_WEEK - HALF_WEEK_S


def _nearest_gps_s(tow_s: float, t_ref_gps_s: float) -> float:
    """GPS seconds of the instant with GPS time of week ``tow_s`` nearest to ``t_ref_gps_s``."""
    return t_ref_gps_s + _wrap_half_week(tow_s - t_ref_gps_s % SECONDS_PER_WEEK)


# --------------------------------------------------------------------------- GPS LNAV

# IS-GPS-200 Table 20-XIV: the data bits (1-based) entering each parity bit D25..D30
_GPS_PARITY_BITS = (
    (1, 2, 3, 5, 6, 10, 11, 12, 13, 14, 17, 18, 20, 23),
    (2, 3, 4, 6, 7, 11, 12, 13, 14, 15, 18, 19, 21, 24),
    (1, 3, 4, 5, 7, 8, 12, 13, 14, 15, 16, 19, 20, 22),
    (2, 4, 5, 6, 8, 9, 13, 14, 15, 16, 17, 20, 21, 23),
    (1, 3, 5, 6, 7, 9, 10, 14, 15, 16, 17, 18, 21, 22, 24),
    (3, 5, 6, 8, 9, 10, 11, 13, 15, 19, 22, 23, 24),
)
# D25, D27, D30 start from D29* of the previous word; D26, D28, D29 from D30*.
_GPS_PARITY_SEED = (29, 30, 29, 30, 30, 29)
_GPS_PARITY_MASKS = tuple(sum(1 << (24 - b) for b in bits) for bits in _GPS_PARITY_BITS)


def _gps_word_parity_ok(dword: int) -> bool:
    """Parity of one LNAV word as u-blox delivers it.

    u-blox right-aligns each 30-bit word (bits 29..6 data d1..d24, already corrected for the
    D30* inversion, bits 5..0 parity) and puts D29*, D30* of the previous word in bits 31, 30.
    """
    d29s, d30s = (dword >> 31) & 1, (dword >> 30) & 1
    data = (dword >> 6) & 0xFFFFFF
    parity = 0
    for mask, seed in zip(_GPS_PARITY_MASKS, _GPS_PARITY_SEED):
        bit = (bin(data & mask).count("1") & 1) ^ (d29s if seed == 29 else d30s)
        parity = (parity << 1) | bit
    return parity == (dword & 0x3F)


@dataclass(frozen=True)
class LnavSubframe:
    """One parity-checked LNAV subframe: 10 words × 24 data bits (parity stripped)."""

    subframe_id: int
    tow_s: float  # GPS time of week at the start of this subframe
    bits: Bits

    def w(self, word: int, bit: int, length: int) -> int:
        """Unsigned field at IS-GPS-200 word number (1–10) and bit number (1–24)."""
        return self.bits.u(24 * (word - 1) + bit - 1, length)

    def ws(self, word: int, bit: int, length: int) -> int:
        return self.bits.s(24 * (word - 1) + bit - 1, length)

    def w2(self, word1: int, bit1: int, len1: int, word2: int, bit2: int, len2: int, signed: bool) -> int:
        p1, p2 = 24 * (word1 - 1) + bit1 - 1, 24 * (word2 - 1) + bit2 - 1
        return self.bits.s2(p1, len1, p2, len2) if signed else self.bits.u2(p1, len1, p2, len2)


def gps_lnav_subframe(dwords: Sequence[int]) -> LnavSubframe | None:
    """One LNAV subframe from the 10 words of an RXM-SFRBX message; None if any parity fails."""
    if len(dwords) < 10:
        return None
    if not all(_gps_word_parity_ok(int(d)) for d in dwords[:10]):
        return None
    bits = _concat(((int(d) >> 6) & 0xFFFFFF, 24) for d in dwords[:10])
    if bits.u(0, 8) != 0x8B:  # TLM preamble
        return None
    sf = LnavSubframe(0, 0.0, bits)
    sid = sf.w(2, 20, 3)
    if not 1 <= sid <= 5:
        return None
    # HOW TOW count (6 s units) is the time of the *next* subframe start.
    tow_s = float((sf.w(2, 1, 17) * 6 - 6) % int(SECONDS_PER_WEEK))
    return LnavSubframe(sid, tow_s, bits)


def decode_gps_lnav_ephemeris(sf1: LnavSubframe, sf2: LnavSubframe, sf3: LnavSubframe, *, sat_id: str,
                              t_ref_gps_s: float) -> KeplerEphemeris | None:
    """GPS LNAV subframes 1–3 (one issue of data) → ephemeris; None if their IODs disagree.

    ``t_ref_gps_s`` is a receive time near the transmission (RAWX): it fixes the full week.
    """
    iodc = sf1.w2(3, 23, 2, 8, 1, 8, signed=False)
    iode2, iode3 = sf2.w(3, 1, 8), sf3.w(10, 1, 8)
    if not (iode2 == iode3 == (iodc & 0xFF)):
        return None
    t_tx = _nearest_gps_s(sf1.tow_s, t_ref_gps_s)
    week_tx = int(t_tx // SECONDS_PER_WEEK)
    if (week_tx % 1024) != sf1.w(3, 1, 10):
        logger.debug("%s: LNAV week %d disagrees with receiver week %d", sat_id, sf1.w(3, 1, 10), week_tx)
        return None
    ura_index = sf1.w(3, 13, 4)
    toc_s = sf1.w(8, 9, 16) * 16.0
    toe_s = sf2.w(10, 1, 16) * 16.0
    fit_flag = sf2.w(10, 17, 1)
    return KeplerEphemeris(
        sat_id=sat_id,
        toc_gps_s=_nearest_gps_s(toc_s, t_tx),
        toe_gps_s=_nearest_gps_s(toe_s, t_tx),
        af0_s=sf1.ws(10, 1, 22) * 2.0**-31,
        af1_sps=sf1.ws(9, 9, 16) * 2.0**-43,
        af2_sps2=sf1.ws(9, 1, 8) * 2.0**-55,
        sqrt_a_sqrtm=sf2.w2(8, 17, 8, 9, 1, 24, signed=False) * 2.0**-19,
        e=sf2.w2(6, 17, 8, 7, 1, 24, signed=False) * 2.0**-33,
        i0_rad=sf3.w2(5, 17, 8, 6, 1, 24, signed=True) * 2.0**-31 * PI,
        omega0_rad=sf3.w2(3, 17, 8, 4, 1, 24, signed=True) * 2.0**-31 * PI,
        omega_rad=sf3.w2(7, 17, 8, 8, 1, 24, signed=True) * 2.0**-31 * PI,
        m0_rad=sf2.w2(4, 17, 8, 5, 1, 24, signed=True) * 2.0**-31 * PI,
        delta_n_radps=sf2.ws(4, 1, 16) * 2.0**-43 * PI,
        idot_radps=sf3.ws(10, 9, 14) * 2.0**-43 * PI,
        omega_dot_radps=sf3.ws(9, 1, 24) * 2.0**-43 * PI,
        cuc_rad=sf2.ws(6, 1, 16) * 2.0**-29,
        cus_rad=sf2.ws(8, 1, 16) * 2.0**-29,
        crc_m=sf3.ws(7, 1, 16) * 2.0**-5,
        crs_m=sf2.ws(3, 9, 16) * 2.0**-5,
        cic_rad=sf3.ws(3, 1, 16) * 2.0**-29,
        cis_rad=sf3.ws(5, 1, 16) * 2.0**-29,
        tgd_s=sf1.ws(7, 17, 8) * 2.0**-31,
        iode=iode2,
        health=sf1.w(3, 17, 6),
        ura_m=GPS_URA_M[ura_index],
        # IS-GPS-200 §20.3.4.4: flag 0 → 4 h; flag 1 → "more than 4 h", 6 h for the IODCs in use.
        fit_interval_s=(6.0 if fit_flag else 4.0) * 3600.0,
    )


def decode_gps_iono_utc(sf4: LnavSubframe) -> tuple[KlobucharParams, int] | None:
    """Subframe 4 page 18 (SV ID 56) → (Klobuchar alpha/beta, GPS−UTC leap seconds ΔtLS)."""
    if sf4.subframe_id != 4 or sf4.w(3, 3, 6) != 56:
        return None
    alpha = (sf4.ws(3, 9, 8) * 2.0**-30, sf4.ws(3, 17, 8) * 2.0**-27,
             sf4.ws(4, 1, 8) * 2.0**-24, sf4.ws(4, 9, 8) * 2.0**-24)
    beta = (sf4.ws(4, 17, 8) * 2.0**11, sf4.ws(5, 1, 8) * 2.0**14,
            sf4.ws(5, 9, 8) * 2.0**16, sf4.ws(5, 17, 8) * 2.0**16)
    leap_s = sf4.ws(9, 1, 8)
    return KlobucharParams(alpha=alpha, beta=beta), leap_s


# --------------------------------------------------------------------------- Galileo I/NAV

def _crc24q_table() -> tuple[int, ...]:
    table = []
    for i in range(256):
        c = i << 16
        for _ in range(8):
            c = ((c << 1) ^ 0x1864CFB) if c & 0x800000 else (c << 1)
        table.append(c & 0xFFFFFF)
    return tuple(table)


_CRC24Q = _crc24q_table()


def crc24q(data: bytes) -> int:
    """CRC-24Q (polynomial 0x1864CFB, zero initial value) of a byte string."""
    crc = 0
    for b in data:
        crc = ((crc << 8) & 0xFFFFFF) ^ _CRC24Q[(crc >> 16) ^ b]
    return crc


def galileo_inav_word(dwords: Sequence[int]) -> tuple[int, Bits] | None:
    """One I/NAV word (type, 128 bits) from an even/odd nominal page pair; None if invalid.

    u-blox puts the even half-page in words 1–4 and the odd half in words 5–8, each 120 bits
    left-aligned in 128. Alert pages and pages failing the CRC-24Q (computed over the even
    half's 114 bits and the odd half's first 82) are rejected.
    """
    if len(dwords) < 8:
        return None
    even = _concat((int(d), 32) for d in dwords[:4])
    odd = _concat((int(d), 32) for d in dwords[4:8])
    if even.u(0, 1) != 0 or odd.u(0, 1) != 1:  # even/odd flags
        return None
    if even.u(1, 1) or odd.u(1, 1):  # alert page
        return None
    protected = _concat(((0, 4), (even.u(0, 114), 114), (odd.u(0, 82), 82)))  # 200 bits = 25 bytes
    if crc24q(protected.value.to_bytes(25, "big")) != odd.u(82, 24):
        return None
    word = _concat(((even.u(2, 112), 112), (odd.u(2, 16), 16)))
    return word.u(0, 6), word


def _galileo_sisa_m(index: int) -> float:
    """SISA index → metres (Galileo OS SIS ICD Table 89); 255 (NAPA) → NaN."""
    if index < 50:
        return index * 0.01
    if index < 75:
        return 0.5 + (index - 50) * 0.02
    if index < 100:
        return 1.0 + (index - 75) * 0.04
    if index < 126:
        return 2.0 + (index - 100) * 0.16
    return float("nan")


def decode_galileo_inav_ephemeris(words: dict[int, Bits], *, sat_id: str, t_ref_gps_s: float) -> KeplerEphemeris | None:
    """I/NAV word types 1–5 of one satellite → ephemeris; None if incomplete or IODnav differs."""
    if not all(k in words for k in (1, 2, 3, 4, 5)):
        return None
    w1, w2, w3, w4, w5 = (words[k] for k in (1, 2, 3, 4, 5))
    iod = w1.u(6, 10)
    if not (w2.u(6, 10) == w3.u(6, 10) == w4.u(6, 10) == iod):
        return None
    if f"E{w4.u(16, 6):02d}" != sat_id:
        return None
    # Word 5 carries GST week and time of week; use it to anchor toe/toc when it is current.
    gst_week, gst_tow = w5.u(73, 12), w5.u(85, 20)
    t_tx = _nearest_gps_s(float(gst_tow), t_ref_gps_s)
    if abs(t_tx - t_ref_gps_s) > 3600.0 or (int(t_tx // SECONDS_PER_WEEK) - 1024) % 4096 != gst_week:
        t_tx = t_ref_gps_s
    e1b_dvs, e1b_hs = w5.u(72, 1), w5.u(69, 2)
    e5b_dvs, e5b_hs = w5.u(71, 1), w5.u(67, 2)
    return KeplerEphemeris(
        sat_id=sat_id,
        toc_gps_s=_nearest_gps_s(w4.u(54, 14) * 60.0, t_tx),
        toe_gps_s=_nearest_gps_s(w1.u(16, 14) * 60.0, t_tx),
        af0_s=w4.s(68, 31) * 2.0**-34,
        af1_sps=w4.s(99, 21) * 2.0**-46,
        af2_sps2=w4.s(120, 6) * 2.0**-59,
        sqrt_a_sqrtm=w1.u(94, 32) * 2.0**-19,
        e=w1.u(62, 32) * 2.0**-33,
        i0_rad=w2.s(48, 32) * 2.0**-31 * PI,
        omega0_rad=w2.s(16, 32) * 2.0**-31 * PI,
        omega_rad=w2.s(80, 32) * 2.0**-31 * PI,
        m0_rad=w1.s(30, 32) * 2.0**-31 * PI,
        delta_n_radps=w3.s(40, 16) * 2.0**-43 * PI,
        idot_radps=w2.s(112, 14) * 2.0**-43 * PI,
        omega_dot_radps=w3.s(16, 24) * 2.0**-43 * PI,
        cuc_rad=w3.s(56, 16) * 2.0**-29,
        cus_rad=w3.s(72, 16) * 2.0**-29,
        crc_m=w3.s(88, 16) * 2.0**-5,
        crs_m=w3.s(104, 16) * 2.0**-5,
        cic_rad=w4.s(22, 16) * 2.0**-29,
        cis_rad=w4.s(38, 16) * 2.0**-29,
        tgd_s=w5.s(57, 10) * 2.0**-32,  # BGD(E1, E5b): the I/NAV clock's single-frequency E1 term
        iode=iod,
        # RINEX 3 Galileo health bits: 0 E1B DVS, 1–2 E1B HS, 6 E5b DVS, 7–8 E5b HS
        health=e1b_dvs | (e1b_hs << 1) | (e5b_dvs << 6) | (e5b_hs << 7),
        ura_m=_galileo_sisa_m(w3.u(120, 8)),
        fit_interval_s=4 * 3600.0,
    )


# --------------------------------------------------------------------------- BeiDou D1

def _bch15_11_parity(info11: int) -> int:
    """Parity (4 bits) of the BCH(15,11) code with generator x^4 + x + 1."""
    r = info11 << 4
    for i in range(14, 3, -1):
        if (r >> i) & 1:
            r ^= 0b10011 << (i - 4)
    return r & 0xF


@dataclass(frozen=True)
class D1Subframe:
    """One BCH-checked BeiDou D1 subframe: 224 information bits (parity stripped)."""

    subframe_id: int
    sow_s: float  # BDT seconds of week at the start of the subframe
    bits: Bits


def beidou_d1_subframe(dwords: Sequence[int]) -> D1Subframe | None:
    """One D1/D2 subframe from the 10 words of an RXM-SFRBX message; None if a BCH check fails.

    u-blox delivers each 30-bit word right-aligned and de-interleaved: word 1 = 15 plain bits,
    11 information bits and 4 parity bits; words 2–10 = 11 + 11 information bits then
    4 + 4 parity bits.
    """
    if len(dwords) < 10:
        return None
    w = [int(d) & 0x3FFFFFFF for d in dwords[:10]]
    if _bch15_11_parity((w[0] >> 4) & 0x7FF) != w[0] & 0xF:
        return None
    for x in w[1:]:
        if _bch15_11_parity((x >> 19) & 0x7FF) != (x >> 4) & 0xF or _bch15_11_parity((x >> 8) & 0x7FF) != x & 0xF:
            return None
    bits = _concat([(w[0] >> 4, 26)] + [(x >> 8, 22) for x in w[1:]])
    if bits.u(0, 11) != 0b11100010010:  # preamble 0x712
        return None
    return D1Subframe(bits.u(15, 3), float(bits.u(18, 20)), bits)


def decode_beidou_d1_ephemeris(sf1: D1Subframe, sf2: D1Subframe, sf3: D1Subframe, *, sat_id: str,
                               t_ref_gps_s: float) -> KeplerEphemeris | None:
    """BeiDou D1 subframes 1–3 (MEO/IGSO) → ephemeris with times in GPS seconds (BDT + 14 s)."""
    b1, b2, b3 = sf1.bits, sf2.bits, sf3.bits
    t_tx = _nearest_gps_s(sf1.sow_s + 14.0, t_ref_gps_s)
    week_bdt = int((t_tx - 14.0) // SECONDS_PER_WEEK) - 1356
    if week_bdt % 8192 != b1.u(48, 13):
        logger.debug("%s: D1 week %d disagrees with receiver BDT week %d", sat_id, b1.u(48, 13), week_bdt)
        return None
    toe_s = ((b2.u(222, 2) << 15) | b3.u(38, 15)) * 8.0  # split over subframes 2 and 3
    return KeplerEphemeris(
        sat_id=sat_id,
        toc_gps_s=_nearest_gps_s(b1.u(61, 17) * 8.0 + 14.0, t_tx),
        toe_gps_s=_nearest_gps_s(toe_s + 14.0, t_tx),
        af0_s=b1.s(173, 24) * 2.0**-33,
        af1_sps=b1.s(197, 22) * 2.0**-50,
        af2_sps2=b1.s(162, 11) * 2.0**-66,
        sqrt_a_sqrtm=b2.u(190, 32) * 2.0**-19,
        e=b2.u(104, 32) * 2.0**-33,
        i0_rad=b3.s(53, 32) * 2.0**-31 * PI,
        omega0_rad=b3.s(159, 32) * 2.0**-31 * PI,
        omega_rad=b3.s(191, 32) * 2.0**-31 * PI,
        m0_rad=b2.s(72, 32) * 2.0**-31 * PI,
        delta_n_radps=b2.s(38, 16) * 2.0**-43 * PI,
        idot_radps=b3.s(145, 14) * 2.0**-43 * PI,
        omega_dot_radps=b3.s(103, 24) * 2.0**-43 * PI,
        cuc_rad=b2.s(54, 18) * 2.0**-31,
        cus_rad=b2.s(136, 18) * 2.0**-31,
        crc_m=b2.s(154, 18) * 2.0**-6,
        crs_m=b2.s(172, 18) * 2.0**-6,
        cic_rad=b3.s(85, 18) * 2.0**-31,
        cis_rad=b3.s(127, 18) * 2.0**-31,
        tgd_s=b1.s(78, 10) * 0.1e-9,  # TGD1 (B1I); the broadcast clock itself refers to B3I
        iode=b1.u(219, 5),  # AODE
        health=b1.u(38, 1),  # SatH1
        ura_m=GPS_URA_M[b1.u(44, 4)],
        fit_interval_s=4 * 3600.0,
    )


# --------------------------------------------------------------------------- stream assembly

@dataclass(frozen=True)
class NavFrame:
    """The words of one RXM-SFRBX message and the receive time it came with."""

    gnss_id: int  # u-blox gnssId: 0 GPS, 1 SBAS, 2 Galileo, 3 BeiDou, 5 QZSS, 6 GLONASS
    sv_id: int
    sig_id: int
    dwords: tuple[int, ...]
    t_ref_gps_s: float


@dataclass(frozen=True)
class NavDecodeResult:
    """Everything :func:`decode_nav_frames` found, plus counters for the report."""

    ephemerides: tuple[KeplerEphemeris, ...]
    iono: KlobucharParams | None
    leap_seconds: int | None
    n_frames_used: int
    n_frames_rejected: int
    n_frames_skipped: int  # signals whose message we do not decode (CNAV, F/NAV, SBAS, ...)
    counts: dict[str, int] = field(default_factory=dict)


# u-blox sigIds that carry the messages decoded here. Galileo sigId 0 and BeiDou/GPS sigId 0
# are included because older receivers (SFRBX version 1) leave the field zero.
_LNAV_SIGS = {0: (0,), 5: (0,)}  # gnssId -> sigIds: GPS L1C/A, QZSS L1C/A
_INAV_SIGS = (0, 1, 5)  # E1-B (and E1-C label from version-1 receivers), E5b-I
_D1_SIGS = (0, 2, 4)  # B1I D1, B2I D1, B3I D1


def _is_beidou_geo(prn: int) -> bool:
    return prn <= 5 or prn >= 59


def decode_nav_frames(frames: Iterable[NavFrame]) -> NavDecodeResult:
    """Assemble and decode ephemerides from a time-ordered sequence of SFRBX frames.

    An ephemeris is emitted once per (satellite, issue of data, toe): the first complete set
    of subframes/words wins; later repetitions of the same issue are identical by design.
    """
    eph: dict[tuple[str, int, float], KeplerEphemeris] = {}
    gps_sf: dict[str, dict[int, LnavSubframe]] = defaultdict(dict)
    gal_words: dict[str, dict[int, Bits]] = defaultdict(dict)
    bds_sf: dict[str, dict[int, D1Subframe]] = defaultdict(dict)
    iono: KlobucharParams | None = None
    leap: int | None = None
    used = rejected = skipped = 0

    def keep(e: KeplerEphemeris | None) -> None:
        if e is not None:
            eph.setdefault((e.sat_id, e.iode, e.toe_gps_s), e)

    for fr in frames:
        if fr.gnss_id in _LNAV_SIGS and fr.sig_id in _LNAV_SIGS[fr.gnss_id]:
            sat = f"G{fr.sv_id:02d}" if fr.gnss_id == 0 else f"J{fr.sv_id:02d}"
            sf = gps_lnav_subframe(fr.dwords)
            if sf is None:
                rejected += 1
                continue
            used += 1
            store = gps_sf[sat]
            store[sf.subframe_id] = sf
            if sf.subframe_id == 4 and fr.gnss_id == 0:
                got = decode_gps_iono_utc(sf)
                if got is not None:
                    iono, leap = got
            if sf.subframe_id in (1, 2, 3) and all(k in store for k in (1, 2, 3)):
                # IODC/IODE agreement (checked in the decoder) ties the three to one issue
                keep(decode_gps_lnav_ephemeris(store[1], store[2], store[3], sat_id=sat,
                                               t_ref_gps_s=fr.t_ref_gps_s))
        elif fr.gnss_id == 2 and fr.sig_id in _INAV_SIGS:
            got = galileo_inav_word(fr.dwords)
            if got is None:
                rejected += 1
                continue
            used += 1
            wtype, word = got
            sat = f"E{fr.sv_id:02d}"
            if 1 <= wtype <= 5:
                words = gal_words[sat]
                if wtype <= 4:  # a new issue of data (IODnav) retires the words of the old one
                    for k in [k for k in (1, 2, 3, 4) if k in words and words[k].u(6, 10) != word.u(6, 10)]:
                        del words[k]
                words[wtype] = word
                keep(decode_galileo_inav_ephemeris(words, sat_id=sat, t_ref_gps_s=fr.t_ref_gps_s))
        elif fr.gnss_id == 3 and fr.sig_id in _D1_SIGS and not _is_beidou_geo(fr.sv_id):
            sf = beidou_d1_subframe(fr.dwords)
            if sf is None:
                rejected += 1
                continue
            used += 1
            sat = f"C{fr.sv_id:02d}"
            store = bds_sf[sat]
            store[sf.subframe_id] = sf
            if sf.subframe_id in (1, 2, 3) and all(k in store for k in (1, 2, 3)):
                s1, s2, s3 = store[1], store[2], store[3]
                # Only subframe 1 carries an issue of data (AODE), and ephemerides change at
                # the hour: accept subframes 1-3 sent within one BDT hour as one issue.
                if len({int(s.sow_s // 3600) for s in (s1, s2, s3)}) == 1:
                    keep(decode_beidou_d1_ephemeris(s1, s2, s3, sat_id=sat, t_ref_gps_s=fr.t_ref_gps_s))
        else:
            skipped += 1

    ephemerides = tuple(sorted(eph.values(), key=lambda e: (e.sat_id, e.toe_gps_s, e.iode)))
    counts: dict[str, int] = defaultdict(int)
    for e in ephemerides:
        counts[e.sat_id[0]] += 1
    return NavDecodeResult(ephemerides, iono, leap, used, rejected, skipped, dict(counts))

