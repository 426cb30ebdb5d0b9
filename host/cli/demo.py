"""``polo demo``: the main job on the emulated default scene, end to end.

Calibrate the default array on the emulated outdoor scene, then locate objects in the emulated room, near and
far, deciding near/far from the data as a robot would, and print each fix beside the truth.
"""

from __future__ import annotations

import argparse

import numpy as np

from polo.calibration.procedure import far_position_m, near_position_m
from polo.cli.common import array_from, positive_int, progress
from polo.cli.main import CommandTree, add_array_option
from polo.evaluation import place_far_objects, place_near_objects, prepare
from polo.localize.locator import Locator


def register(tree: CommandTree) -> None:
    p = tree.top.add_parser("demo", help="calibrate outdoors, then locate objects in a room (emulated)")
    p.add_argument("--scene", default="room", help="emulated scene to locate objects in")
    p.add_argument("--objects", type=positive_int, default=4, help="objects each in the far and the near range")
    p.add_argument("--seed", type=int, default=2024, help="seed of the scene, placements and noise")
    add_array_option(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    array = array_from(args)
    progress(f"array {array.name}: {array.count} elements, {100 * array.spacing_m:g} cm, "
             f"{array.frequency_hz / 1e6:g} MHz")
    setup = prepare(array, args.scene, args.seed, progress=progress)
    locator = Locator(array, setup.calibration)
    rng = np.random.default_rng([args.seed, 9])
    theta, dist = place_far_objects(setup.scene, rng, args.objects)
    near = place_near_objects(setup.scene, rng, args.objects)
    positions = np.vstack([far_position_m(theta, dist), near_position_m(near[:, 0], near[:, 1])])
    snaps = setup.meter.snapshots(positions, 8, rng)
    print(f"{'object':>8} {'truth':>30} {'fix':>34} {'error':>10}")
    for k, (pos, snap) in enumerate(zip(positions, snaps, strict=True)):
        truth_theta = np.rad2deg(np.arctan2(pos[0], pos[1]))
        truth = f"{truth_theta:+6.1f} deg at {np.hypot(pos[0], pos[1]):.2f} m (x {pos[1]:.2f}, y {pos[0]:+.2f})"
        if not snap.valid:
            print(f"{k + 1:>8} {truth:>30}   no reply: the reader does not power this tag ({', '.join(snap.flags)})")
            continue
        fix = locator.locate(snap)
        if fix.location is not None:
            loc = fix.location
            err = np.hypot(loc.x_m - pos[1], loc.y_m - pos[0])
            print(f"{k + 1:>8} {truth:>30}   near: x {loc.x_m:.3f} m, y {loc.y_m:+.3f} m  {100 * err:7.1f} cm")
        else:
            assert fix.direction is not None
            err = abs(fix.direction.theta_deg - truth_theta)
            paths = ", ".join(f"{np.rad2deg(t):+.1f}" for t in fix.direction.paths_theta_rad[1:3])
            more = f" (other paths {paths})" if paths else ""
            print(f"{k + 1:>8} {truth:>30}   far: {fix.direction.theta_deg:+6.1f} deg{more:<18} {err:7.2f} deg")
    return 0
