"""What the calibration measures with: a :class:`Meter` delivers one TCE snapshot (POLO eq. 7-8) of the tag
where the :class:`~polo.calibration.positioner.Positioner` has just put it.

A live session implements :class:`Meter` directly: ``measure`` ignores ``position_m`` and ``rng`` (the tag is
really there), collects ``packets`` EPC replies of the calibration tag from the receiver, and returns the
snapshot with the decode rate it saw (replies with a good CRC over all replies); it raises
:class:`polo.errors.DeviceError` when the board or the radio is lost, which stops the procedure with the journal
intact. The emulators, which take the position, plug in through :class:`SnapshotMeterAdapter`.

A calibration over several reader channels needs a :class:`ChannelMeter`, which measures on a given channel:
both emulators do (their ``at_channel``: channel level and the signal chain), and so does the live session
(:class:`polo.session.SessionMeter`, which waits for a snapshot on the channel); a meter without ``measure_on``
measures on one channel only and the procedure refuses a plan of several.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from polo.errors import CalibrationError
from polo.sdr.snapshot import ChannelSnapshot


@dataclass(frozen=True)
class Measurement:
    """One snapshot and, when the receiver knows it, the share of the tag's replies that decoded."""

    snapshot: ChannelSnapshot
    decode_rate: float | None = None


class Meter(Protocol):
    """Measures the tag the positioner placed at ``position_m`` (3,), world frame, from ``packets`` packets."""

    def measure(self, position_m: np.ndarray, packets: int, rng: np.random.Generator) -> Measurement:
        ...


class ChannelMeter(Meter, Protocol):
    """A :class:`Meter` that can also measure with the reader on ``channel_hz``."""

    def measure_on(self, channel_hz: float, position_m: np.ndarray, packets: int,
                   rng: np.random.Generator) -> Measurement:
        ...


class SnapshotMeter(Protocol):
    """Measures TCE snapshots of a tag at known world positions (P, 3): the emulators' interface
    (:class:`polo.sdr.emulator.measure.ChannelLevelTce`, :class:`polo.sdr.emulator.signal_chain.SignalChainTce`)."""

    def snapshots(self, tag_positions_m: np.ndarray, packets: int, rng: np.random.Generator) -> list[ChannelSnapshot]:
        ...


class SnapshotMeterAdapter:
    """A :class:`Meter` over a :class:`SnapshotMeter`: the emulator is told the position, moving is automatic."""

    def __init__(self, meter: SnapshotMeter) -> None:
        self.meter = meter

    def measure(self, position_m: np.ndarray, packets: int, rng: np.random.Generator) -> Measurement:
        snap = self.meter.snapshots(np.asarray(position_m, dtype=float).reshape(1, 3), packets, rng)[0]
        # The signal chain keeps its receiver's last result; its counts give the decode rate.
        result = getattr(self.meter, "last_result", None)
        status = getattr(result, "status", None)
        rate = getattr(status, "decode_success", None)
        return Measurement(snap, None if rate is None else float(rate))

    def measure_on(self, channel_hz: float, position_m: np.ndarray, packets: int,
                   rng: np.random.Generator) -> Measurement:
        """The measurement with the emulated reader fixed on ``channel_hz`` (the meter's ``at_channel``)."""
        at = getattr(self.meter, "at_channel", None)
        if at is None:
            raise CalibrationError(f"{type(self.meter).__name__} emulates one reader channel only; calibrate "
                                   "several channels on an emulator that holds the reader on a channel "
                                   "(--channel-level or --emulated)")
        return SnapshotMeterAdapter(at(channel_hz)).measure(position_m, packets, rng)
