"""Fixes as JSON Lines: the one output format of `polo run` and `polo replay --calibration`.

One object per fix, in the array's frame (metres; x along the array, element 1 at negative x; y broadside;
directions from broadside, positive towards +x; named ``"frame": "array"``):

    {"type": "fix", "utc": "2026-12-17T10:00:00.123456Z", "sample": 1234567, "time_s": 0.308642,
     "epc": "E200...", "mode": "far", "frame": "array", "theta_deg": 12.345, "theta_std_deg": 1.2,
     "paths_deg": [12.3, -40.1], "packets": 8, "channel_hz": 922503700.0, "los": "unknown", "flags": []}

near fixes carry ``x_m``, ``y_m`` and ``cov_m2`` (2 x 2, m^2) instead of ``theta_deg``, ``theta_std_deg`` and
``paths_deg``. ``sample`` is one past the last sample of the last packet used, on the capture's sample clock;
``time_s`` the same in seconds; ``utc`` the capture's start time plus ``time_s`` (so a recording's replay
writes the same line as the live run). ``los`` is "los" or "nlos" once the robot's motion has told the paths
apart, "unknown" before.
"""

from __future__ import annotations

import json
from datetime import datetime, timedelta
from typing import Any

import numpy as np

from polo.localize.locator import Fix, Locator
from polo.localize.uncertainty import direction_std_rad, location_cov_m2
from polo.sdr.snapshot import ChannelSnapshot


def utc_text(when: datetime) -> str:
    """ISO 8601 UTC with microseconds and a Z."""
    return when.isoformat(timespec="microseconds").replace("+00:00", "Z")


def fix_record(fix: Fix, snapshot: ChannelSnapshot, locator: Locator, *, sample_rate_hz: float,
               start_utc: datetime | None, los: str = "unknown") -> dict[str, Any]:
    """The JSON object of one fix (see the module docstring)."""
    end = snapshot.end_sample
    time_s = None if end is None else end / sample_rate_hz
    out: dict[str, Any] = {
        "type": "fix",
        "utc": None if start_utc is None or time_s is None else utc_text(start_utc + timedelta(seconds=time_s)),
        "sample": end,
        "time_s": None if time_s is None else round(time_s, 6),
        "epc": snapshot.epc,
        "mode": "near" if fix.near else "far",
        "frame": "array",
    }
    flags = list(snapshot.flags)
    if fix.direction is not None:
        d = fix.direction
        out["theta_deg"] = round(d.theta_deg, 3)
        out["theta_std_deg"] = round(float(np.rad2deg(direction_std_rad(locator, snapshot, d))), 3)
        out["paths_deg"] = [round(float(np.rad2deg(t)), 2) for t in d.paths_theta_rad[:4]]
        flags += list(d.flags)
    if fix.location is not None:
        loc = fix.location
        x_m, y_m = loc.array_xy_m
        out["x_m"] = round(float(x_m), 4)
        out["y_m"] = round(float(y_m), 4)
        out["cov_m2"] = [[round(float(v), 8) for v in row] for row in location_cov_m2(locator, snapshot, loc)]
        flags += list(loc.flags)
    out["packets"] = snapshot.packets
    out["channel_hz"] = None if snapshot.channel_hz is None else round(snapshot.channel_hz, 1)
    out["los"] = los
    out["flags"] = flags
    return out


def fix_line(record: dict[str, Any]) -> str:
    """One JSON Lines line (compact, keys in the documented order)."""
    return json.dumps(record, separators=(",", ":"))
