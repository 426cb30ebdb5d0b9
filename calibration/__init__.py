"""The one-time calibration (POLO III-C, III-D): the CCC reference and the CIM far and near models
(`model`), the plan of placements, the journaled procedure and its positioners, the file format, quality
checks and figures.

Nothing is imported here: the modules are imported by name.
"""

__all__ = [
    "checks", "fileformat", "hop_check", "journal", "meter", "model", "plan", "plots", "positioner", "procedure",
    "range_check"
]
