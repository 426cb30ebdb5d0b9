"""Localization from calibrated channels: the equivalent array, SSDE and array interpolation (far range), NRP
(near range), the near/far decision, LOS/NLOS, fusion over poses and channels, fix uncertainty and the CRB, and
the ArrayTrack and RFly baselines; the `locator` puts them together.

Nothing is imported here: the modules are imported by name.
"""

__all__ = [
    "arraytrack", "crb", "delay", "diversity", "doa", "equivalent_array", "fusion", "interpolation", "locator",
    "losnlos", "music", "nearfar", "nrp", "rfly", "ssde", "uncertainty"
]
