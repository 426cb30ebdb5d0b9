"""The robot's motion in the emulator: scenes are defined around the array, so moving the robot moves the
world the other way. Translation only (the array keeps its heading)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from polo.sdr.emulator.scene import Scene


def _shift(point: tuple[float, float, float], offset: np.ndarray) -> tuple[float, float, float]:
    p = np.asarray(point, dtype=float) - offset
    return (float(p[0]), float(p[1]), float(p[2]))


def scene_seen_from(scene: Scene, robot_xy_m: np.ndarray) -> Scene:
    """The scene in the frame of an array that has moved by ``robot_xy_m`` (world x, y) from the origin."""
    offset = np.array([robot_xy_m[0], robot_xy_m[1], 0.0])
    (x0, x1), (y0, y1) = scene.bounds_m
    return replace(
        scene,
        walls=tuple(replace(w, point_m=_shift(w.point_m, offset)) for w in scene.walls),
        scatterers=tuple(replace(s, position_m=_shift(s.position_m, offset)) for s in scene.scatterers),
        people=tuple(replace(p, start_m=_shift(p.start_m, offset)) for p in scene.people),
        bounds_m=((x0 - offset[0], x1 - offset[0]), (y0 - offset[1], y1 - offset[1])),
    )
