"""EPC Gen2 link timing (Gen2 section 6.3.1.2 and 6.3.1.6, Tables 6.9 and 6.16)."""

from __future__ import annotations

DELIMITER_S = 12.5e-6


def blf_hz(dr: float, trcal_s: float) -> float:
    """Backscatter link frequency set by a Query's preamble: BLF = DR / TRcal."""
    return dr / trcal_s


def t1_nominal_s(rtcal_s: float, blf: float) -> float:
    """Nominal reader-to-tag turnaround T1 = max(RTcal, 10 Tpri), from the reader's last rising edge."""
    return max(rtcal_s, 10.0 / blf)


def t1_limits_s(rtcal_s: float, blf: float, frt: float = 0.22) -> tuple[float, float]:
    """Allowed T1 range: MAX(RTcal, 10 Tpri) x (1 -/+ |FrT|) -/+ 2 us (FrT up to 22 %)."""
    nominal = t1_nominal_s(rtcal_s, blf)
    return nominal * (1.0 - frt) - 2e-6, nominal * (1.0 + frt) + 2e-6


def t2_limits_s(blf: float) -> tuple[float, float]:
    """Tag-to-reader turnaround T2: 3 to 20 Tpri after the tag's last symbol."""
    return 3.0 / blf, 20.0 / blf
