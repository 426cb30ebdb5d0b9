"""Synthetic-aperture localization from the reader's own phase reports (PEC, Zhao et al.; Tagoram hologram).

The reader (live over LLRP, a recorded log, or the emulator's phase model) gives `PhaseReports`; `hologram`
and `pec` turn each tag's reports along the robot's path into a position with its uncertainty.
"""

__all__ = [
    "aoa", "aperture", "bearings", "evaluation", "fix", "hologram", "isar", "isar_eval", "isar_sar", "joint",
    "kernels", "logs", "model", "pec", "pec_kernels", "sllurp_reports"
]
