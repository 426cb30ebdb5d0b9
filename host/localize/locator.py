"""The POLO localization pipeline of Fig. 7 on one snapshot: CCC, near/far decision, then SSDE or NRP."""

from __future__ import annotations

from dataclasses import dataclass

from polo.array import ArrayDefinition
from polo.calibration.model import Calibration
from polo.errors import CalibrationError
from polo.localize.doa import DirectionFix, SsdeConfig
from polo.localize.nrp import LocationFix, Nrp, NrpConfig
from polo.localize.ssde import Ssde
from polo.sdr.snapshot import ChannelSnapshot


@dataclass(frozen=True)
class Fix:
    """A fix of one object: a direction in the far range, a 2-D position in the near range."""

    epc: str
    near: bool
    direction: DirectionFix | None
    location: LocationFix | None


class Locator:
    """SSDE and NRP built once for an array and its calibration."""

    def __init__(self, array: ArrayDefinition, calibration: Calibration, ssde: SsdeConfig = SsdeConfig(),
                 nrp: NrpConfig = NrpConfig()):
        if calibration.metadata.array_sha256 != array.sha256:
            raise CalibrationError(
                f"the calibration was made for array '{calibration.metadata.array_name}', not '{array.name}'; "
                "pass the matching --array or recalibrate"
            )
        self.array = array
        self.calibration = calibration
        self.ssde = Ssde(array, calibration.ccc, calibration.cim_far, ssde)
        self.nrp = Nrp.from_calibration(array, calibration, nrp)

    def is_near(self, snapshot: ChannelSnapshot) -> bool:
        """POLO III-G on the snapshot's similarity map."""
        gamma = self.nrp.similarity(self.calibration.ccc.calibrate(snapshot))
        return self.calibration.near_far.is_near(gamma)

    def locate(self, snapshot: ChannelSnapshot) -> Fix:
        if self.is_near(snapshot):
            return Fix(snapshot.epc, True, None, self.nrp.estimate(snapshot))
        return Fix(snapshot.epc, False, self.ssde.estimate(snapshot), None)
