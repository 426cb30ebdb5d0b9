"""What a calibration per reader channel buys: far accuracy on a hopping reader's snapshots with a file measured on
every channel of its plan against a file measured on one channel (the paper's, POLO III-D2).

Both files come from the same emulated outdoor scene, physical array and plan; only the channels differ. The
objects are placed in rooms of several seeds and measured by the hopping reader at channel level, each
snapshot tagged with its channel; SSDE (III-E) locates every snapshot with each file, through
:class:`~polo.localize.locator.Locator` (the per-channel file gives the model of the snapshot's channel), and
the errors against the placements, which the localizers never see, are compared on the same snapshots.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from polo.array import ArrayDefinition
from polo.calibration.model import Calibration
from polo.calibration.plan import CalibrationPlan
from polo.calibration.procedure import run_calibration
from polo.errors import PoloError
from polo.evaluation import (
    angle_error_deg,
    far_position_m,
    place_far_objects,
)
from polo.localize.locator import Locator
from polo.localize.ssde import SsdeConfig
from polo.sdr.emulator.measure import ChannelLevelTce, HopSchedule
from polo.sdr.emulator.physics import UNIT_SEED, ArrayPhysics
from polo.sdr.emulator.scene import make_scene
from polo.sdr.gen2.regions import channel_plan

Progress = Callable[[str], None]


@dataclass(frozen=True)
class HopCheck:
    """The comparison's set-up: ``hop`` a plan of ``hw/regions.toml``, room ``seeds``, ``points`` far objects per
    room, ``packets`` per snapshot, the calibration's outdoor ``calibration_seed`` and ``plan``;
    ``channel_stride`` k: the per-channel file holds every k-th channel of the plan only (the others are served
    by the nearest, flagged)."""

    hop: str = "fcc"
    scene: str = "room"
    seeds: tuple[int, ...] = (1, 2, 3, 4, 5)
    points: int = 40
    packets: int = 8
    calibration_seed: int = 0
    plan: CalibrationPlan = CalibrationPlan()
    mode: str = "equivalent"
    channel_stride: int = 1


def calibrations(physics: ArrayPhysics, check: HopCheck) -> tuple[Calibration, Calibration]:
    """The file of one channel and the file of every channel of ``check.hop``, both with their near grid on the
    plan's channel nearest the array's frequency (the one-channel file is that channel's)."""
    array = physics.array
    outdoor = ChannelLevelTce(physics, make_scene("outdoor", seed=check.calibration_seed))
    centres = tuple(float(f) for f in channel_plan(check.hop).centres_hz[::check.channel_stride])
    near = centres[int(np.argmin(np.abs(np.array(centres) - array.frequency_hz)))]
    seed = [check.calibration_seed, 1]
    single = run_calibration(array, outdoor.at_channel(near), np.random.default_rng(seed),
                             replace(check.plan, frequency_hz=near))
    per_channel = run_calibration(array, outdoor, np.random.default_rng(seed),
                                  replace(check.plan, frequency_hz=near, channels_hz=centres))
    return single, per_channel


def hop_check(array: ArrayDefinition, check: HopCheck = HopCheck(), progress: Progress | None = None) -> dict:
    """Mean far error (deg) per room seed and over all, with each file, on the same hopping snapshots."""
    if progress:
        progress(f"calibrating on one channel and on every {check.channel_stride}. of the "
                 f"{channel_plan(check.hop).count} channels of '{check.hop}' (channel level)")
    physics = ArrayPhysics.build(array, seed=UNIT_SEED)  # one object: its carriers are solved once for all
    single, per_channel = calibrations(physics, check)
    config = SsdeConfig(mode=check.mode)
    locators = {"single_channel": Locator(array, single, config), "per_channel": Locator(array, per_channel, config)}
    rooms: list[dict] = []
    errors: dict[str, list[np.ndarray]] = {k: [] for k in locators}
    for seed in check.seeds:
        scene = make_scene(check.scene, seed=seed)
        hop = HopSchedule.from_plan(check.hop, seed)
        meter = ChannelLevelTce(physics, scene, hop=hop)
        rng = np.random.default_rng([seed, 2])
        theta, dist = place_far_objects(scene, rng, check.points)
        # One object per dwell, at a random moment in it: the snapshots spread over the plan's channels.
        starts = hop.dwell_s * (np.arange(check.points) + rng.uniform(0.0, 1.0, check.points))
        got = meter.snapshots(far_position_m(theta, dist), check.packets, rng, start_times_s=starts)
        ok = np.array([s.valid for s in got])
        theta, snaps = theta[ok], [s for s, good in zip(got, ok, strict=True) if good]
        if not snaps:
            raise PoloError(f"no far object in '{check.scene}' seed {seed} answered the reader")
        room: dict = {"seed": seed, "answered": len(snaps), "channels_seen": len({s.channel_hz for s in snaps})}
        for name, loc in locators.items():
            est = np.array([loc.ssde_for(s.channel_hz)[0].estimate(s).theta_rad for s in snaps])
            err = angle_error_deg(est, theta)
            errors[name].append(err)
            room[f"{name}_mean_error_deg"] = float(np.mean(err))
        rooms.append(room)
        if progress:
            progress(f"{check.scene} seed {seed}: {room['single_channel_mean_error_deg']:.3f} deg with one channel, "
                     f"{room['per_channel_mean_error_deg']:.3f} deg per channel")
    diff = np.concatenate(errors["single_channel"]) - np.concatenate(errors["per_channel"])
    per_room = np.array([r["single_channel_mean_error_deg"] - r["per_channel_mean_error_deg"] for r in rooms])
    return {
        "hop": check.hop, "scene": check.scene, "seeds": list(check.seeds), "points_per_seed": check.points,
        "packets": check.packets, "mode": check.mode, "single_channel_hz": single.metadata.frequency_hz,
        "channels": int(per_channel.channels_hz.size),
        "single_channel_mean_error_deg": float(np.mean(np.concatenate(errors["single_channel"]))),
        "per_channel_mean_error_deg": float(np.mean(np.concatenate(errors["per_channel"]))),
        "gain_mean_deg": float(np.mean(diff)),
        "gain_stderr_deg": float(np.std(per_room, ddof=1) / np.sqrt(per_room.size)) if per_room.size > 1 else None,
        "rooms": rooms,
    }
