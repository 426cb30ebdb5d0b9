"""Propagation scenes: free space, walls by the image method, point scatterers, drifting people.

Every source (object tag, reader) is a short vertical (z) dipole; its field is the exact Hertzian-dipole
E_z (near-field terms included, the near range starts at 0.4 m), normalised so that the broadside far
field is e^{-jkr}/r. Where things are (the robot's pose): the array frame is the world frame (array along
x at the origin, broadside +y, see hw/arrays/default.toml); walls are placed around it so that the far
range (2-6 m) and near range (0.4-1 m) fit where the scene allows it (`Scene.inside`).

Reflection (image method): a vertical wall reflects a z-dipole as a z-dipole image times the Fresnel
coefficient for E perpendicular to the plane of incidence (TE; exact when source and observer are at the
same height, which is the 2-D geometry of POLO); the floor, perpendicular to the dipoles, uses the TM
(vertical-polarisation) coefficient. Each coefficient is evaluated at the incidence angle of the unfolded
ray to every observation point (every NEC segment), so the 0.9 m array sees the angle change across it.
Wall images go to second order (ordered pairs of distinct walls) and every one is mirrored in the floor,
which is the exact image set of a box whose floor is perpendicular to its walls.

Materials: ITU-R P.2040-1, Table 3, eta = a f^b - j 17.98 c f^d / f (f in GHz): concrete
a = 5.24, c = 0.0462, d = 0.7822 (|Gamma| ~ 0.4 at normal incidence, 0.3-0.5 as measured for indoor
walls); medium-dry ground a = 15, b = -0.1, c = 0.035, d = 1.63 (floor of the outdoor site).

Point scatterers (metal furniture) re-radiate isotropically with a scattering length s = sqrt(sigma/4 pi)
and a phase; a bistatic RCS of ~1-3 m^2 is typical of a metal cabinet at UHF off its specular direction.
Scatterers and people are single-bounce paths (no wall or floor images of them).

Background drift: people walking at ~1 m/s (typical indoor walking speed 0.8-1.4 m/s) with a human RCS of
~0.5 m^2 at UHF (measured human RCS at 1 GHz spans -5 to 0 dBsm). They bounce between the scene's
bounds; their paths move with a Doppler of up to 2 v / lambda ~ 6 Hz. Drift off: ``people=()``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from polo.errors import PoloError

SCENE_NAMES: tuple[str, ...] = ("outdoor", "room", "corridor", "nlos")

Pattern = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Material:
    """ITU-R P.2040 material model: relative permittivity a f^b, conductivity c f^d S/m (f in GHz)."""

    name: str
    a: float
    b: float
    c: float
    d: float

    def permittivity(self, frequency_hz: float) -> complex:
        f_ghz = frequency_hz / 1e9
        return complex(self.a * f_ghz**self.b, -17.98 * self.c * f_ghz**self.d / f_ghz)


CONCRETE = Material("concrete", 5.24, 0.0, 0.0462, 0.7822)
MEDIUM_DRY_GROUND = Material("medium dry ground", 15.0, -0.1, 0.035, 1.63)


@dataclass(frozen=True)
class Wall:
    """An infinite vertical plane {p : (p - point) . normal = 0}, normal horizontal, pointing into the scene."""

    point_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    material: Material = CONCRETE


@dataclass(frozen=True)
class Floor:
    """The horizontal floor/ground at z = -height_m (the array and the tags are at z ~ 0)."""

    height_m: float
    material: Material


@dataclass(frozen=True)
class Scatterer:
    """An isotropic point scatterer: scattered field = s * e^{-jk r1}/r1 * e^{-jk r2}/r2."""

    position_m: tuple[float, float, float]
    scattering_m: complex


@dataclass(frozen=True)
class Walker:
    """A person walking at constant speed, bouncing between the scene bounds (background drift)."""

    start_m: tuple[float, float, float]
    velocity_m_s: tuple[float, float, float]
    scattering_m: complex


@dataclass(frozen=True)
class Scene:
    """A propagation environment around the array; all parts can be removed with `dataclasses.replace`."""

    name: str
    walls: tuple[Wall, ...] = ()
    wall_order: int = 1
    floor: Floor | None = None
    scatterers: tuple[Scatterer, ...] = ()
    people: tuple[Walker, ...] = ()
    los_loss_db: float = 0.0
    bounds_m: tuple[tuple[float, float], tuple[float, float]] = ((-50.0, 50.0), (-50.0, 50.0))
    description: str = field(default="", compare=False)

    def without_multipath(self) -> Scene:
        """Free space: no walls, floor, scatterers or LOS obstacle (the people, if any, stay)."""
        return replace(self, walls=(), floor=None, scatterers=(), los_loss_db=0.0)

    def without_drift(self) -> Scene:
        return replace(self, people=())

    def inside(self, points_m: np.ndarray) -> np.ndarray:
        """True where points (..., 2 or 3) lie inside the scene's walls (x, y bounds)."""
        pts = np.asarray(points_m, dtype=float)
        (x0, x1), (y0, y1) = self.bounds_m
        return (pts[..., 0] > x0) & (pts[..., 0] < x1) & (pts[..., 1] > y0) & (pts[..., 1] < y1)

    def image_sources(self, source_m: np.ndarray) -> tuple[np.ndarray, list[tuple[int, ...]]]:
        """Wall images of sources (B, 3): positions (B, K, 3) and, per image, the walls hit in order.

        Image 0 is the source itself (the LOS path). The floor is not included here (see `field`).
        """
        src = np.asarray(source_m, dtype=float)
        images = [src]
        walls_hit: list[tuple[int, ...]] = [()]
        frontier: list[tuple[np.ndarray, tuple[int, ...]]] = [(src, ())]
        for _ in range(self.wall_order):
            nxt: list[tuple[np.ndarray, tuple[int, ...]]] = []
            for pos, hit in frontier:
                for w, wall in enumerate(self.walls):
                    if hit and hit[-1] == w:
                        continue
                    n = np.asarray(wall.normal, dtype=float)
                    dist = (pos - np.asarray(wall.point_m)) @ n
                    img = pos - 2.0 * dist[..., None] * n
                    nxt.append((img, hit + (w,)))
            images.extend(p for p, _ in nxt)
            walls_hit.extend(h for _, h in nxt)
            frontier = nxt
        return np.stack(images, axis=-2), walls_hit

    def field(self, source_m: np.ndarray, points_m: np.ndarray, wavenumber_rad_m: float,
              frequency_hz: float, observer_pattern: Pattern | None = None) -> np.ndarray:
        """Static E_z (B, M) at points (M, 3) from unit z-dipole sources (B, 3): LOS + images + scatterers.

        ``observer_pattern`` maps unit vectors (..., 3) from an observation point towards where each
        path arrives from (the image, or the scatterer) to the observing antenna's field gain; used for
        the reader's directional antenna (by reciprocity the field at the reader from a tag is the
        field at the tag from the reader).
        """
        src = np.atleast_2d(np.asarray(source_m, dtype=float))
        pts = np.asarray(points_m, dtype=float)
        images, walls_hit = self.image_sources(src)
        coef = np.ones(images.shape[:2], dtype=complex)
        coef[:, 0] = 10.0 ** (-self.los_loss_db / 20.0)
        # incidence cosine of the unfolded ray at each wall, per observation point: (B, K, M)
        diff = pts[None, None, :, :] - images[:, :, None, :]
        dist = _norm(diff)
        gamma = np.ones(dist.shape, dtype=complex)
        for w, wall in enumerate(self.walls):
            # every reflection on wall w has the incidence angle of the unfolded ray with its normal
            count = np.array([hit.count(w) for hit in walls_hit])
            k = np.flatnonzero(count)
            cos_i = np.abs(diff[:, k] @ np.asarray(wall.normal)) / dist[:, k]
            gamma[:, k] *= fresnel_te(cos_i, wall.material.permittivity(frequency_hz)) ** count[k][:, None]
        total = np.einsum("bk,bkm->bm", coef, gamma * _observed(observer_pattern, diff, dist)
                          * dipole_ez(diff, dist, wavenumber_rad_m))
        if self.floor is not None:
            mirror = images.copy()
            mirror[..., 2] = -2.0 * self.floor.height_m - mirror[..., 2]
            mdiff = pts[None, None, :, :] - mirror[:, :, None, :]
            mdist = _norm(mdiff)
            cos_f = np.abs(mdiff[..., 2]) / mdist
            eps = self.floor.material.permittivity(frequency_hz)
            total += np.einsum("bk,bkm->bm", coef, gamma * fresnel_tm(cos_f, eps)
                               * _observed(observer_pattern, mdiff, mdist) * dipole_ez(mdiff, mdist, wavenumber_rad_m))
        for sc in self.scatterers:
            via = np.asarray(sc.position_m, dtype=float)
            leg = _two_leg(src, via, pts, wavenumber_rad_m)
            if observer_pattern is not None:
                towards = via - pts
                leg = leg * observer_pattern(towards / _norm(towards)[..., None])[None, :]
            total += sc.scattering_m * leg
        return total

    def drift_field(self, source_m: np.ndarray, points_m: np.ndarray, wavenumber_rad_m: float,
                    time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-person E_z (B, T, Q, M) via the walking people at times (B, T), and the Doppler (B, T, Q).

        The Doppler omega (rad/s) is the rate of the path phase -k (r1 + r2) to the points' centroid, so
        ``field * exp(1j * omega * tau)`` continues each path for a short time tau (slots of one packet).
        """
        src = np.atleast_2d(np.asarray(source_m, dtype=float))
        pts = np.asarray(points_m, dtype=float)
        t = np.asarray(time_s, dtype=float).reshape(src.shape[0], -1)
        q = len(self.people)
        if not q:
            return (np.zeros(t.shape + (0, len(pts)), dtype=complex), np.zeros(t.shape + (0,)))
        pos, vel = self.walker_state(t)                                   # (B, T, Q, 3) each
        s = np.array([p.scattering_m for p in self.people])
        d1 = pos - src[:, None, None, :]
        r1 = _norm(d1)                                                    # (B, T, Q)
        r2 = _norm(pts[None, None, None, :, :] - pos[..., None, :])       # (B, T, Q, M)
        # a body is no point scatterer at arm's length: its amplitude is held at the 1 m value
        leg1 = s * np.exp(-1j * wavenumber_rad_m * r1) / np.maximum(r1, 1.0)
        fields = leg1[..., None] * np.exp(-1j * wavenumber_rad_m * r2) / np.maximum(r2, 1.0)
        centre = pts.mean(axis=0)
        d2 = pos - centre
        rate = np.sum(vel * (d1 / _norm(d1)[..., None] + d2 / _norm(d2)[..., None]), axis=-1)
        return fields, -wavenumber_rad_m * rate

    def walker_state(self, time_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities (..., Q, 3) of the people at times (...), bouncing inside the bounds."""
        t = np.asarray(time_s, dtype=float)[..., None, None]
        start = np.array([p.start_m for p in self.people]).reshape(-1, 3)
        vel = np.array([p.velocity_m_s for p in self.people]).reshape(-1, 3)
        margin = 0.3
        lo = np.array([self.bounds_m[0][0] + margin, self.bounds_m[1][0] + margin, 0.0])
        span = np.array([self.bounds_m[0][1] - self.bounds_m[0][0] - 2 * margin,
                         self.bounds_m[1][1] - self.bounds_m[1][0] - 2 * margin, 1.0])
        u = np.mod(start - lo + vel * t, 2.0 * span)
        back = u > span
        pos = np.where(back, 2.0 * span - u, u) + lo
        pos[..., 2] = start[:, 2]
        return pos, np.where(back, -vel, vel) * np.ones_like(pos)


def _observed(pattern: Pattern | None, diff: np.ndarray, dist: np.ndarray) -> np.ndarray | float:
    """The observer's gain for rays arriving along ``diff`` (from the image to the point)."""
    return 1.0 if pattern is None else pattern(-diff / dist[..., None])


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def dipole_ez(diff_m: np.ndarray, dist_m: np.ndarray, wavenumber_rad_m: float) -> np.ndarray:
    """E_z of a unit z-directed Hertzian dipole at offsets ``diff_m`` (..., 3), far field e^{-jkr}/r at broadside.

    E_z = e^{-jkr} [ (1 - c^2)/r + (3 c^2 - 1)(1/(k^2 r^3) + j/(k r^2)) ], c = cos(angle to z).
    """
    c2 = (diff_m[..., 2] / dist_m) ** 2
    k = wavenumber_rad_m
    r = dist_m
    return np.exp(-1j * k * r) * ((1.0 - c2) / r + (3.0 * c2 - 1.0) * (1.0 / (k * k * r**3) + 1j / (k * r * r)))


def fresnel_te(cos_i: np.ndarray, eps: complex) -> np.ndarray:
    """Fresnel reflection coefficient, E perpendicular to the plane of incidence (-1 for metal)."""
    root = np.sqrt(eps - (1.0 - cos_i**2))
    return (cos_i - root) / (cos_i + root)


def fresnel_tm(cos_i: np.ndarray, eps: complex) -> np.ndarray:
    """Fresnel coefficient, E in the plane of incidence, sign such that metal gives +1 (vertical dipole image)."""
    root = np.sqrt(eps - (1.0 - cos_i**2))
    return (eps * cos_i - root) / (eps * cos_i + root)


def _two_leg(src: np.ndarray, via: np.ndarray, pts: np.ndarray, k: float) -> np.ndarray:
    r1 = np.linalg.norm(src - via, axis=-1)                 # (B,)
    r2 = np.linalg.norm(pts - via, axis=-1)                 # (M,)
    return (np.exp(-1j * k * r1) / r1)[:, None] * (np.exp(-1j * k * r2) / r2)[None, :]


def _walls_box(x0: float, x1: float, y0: float, y1: float, material: Material = CONCRETE) -> tuple[Wall, ...]:
    return (
        Wall((x0, 0.0, 0.0), (1.0, 0.0, 0.0), material),
        Wall((x1, 0.0, 0.0), (-1.0, 0.0, 0.0), material),
        Wall((0.0, y0, 0.0), (0.0, 1.0, 0.0), material),
        Wall((0.0, y1, 0.0), (0.0, -1.0, 0.0), material),
    )


def _scatterers(rng: np.random.Generator, count: int, xs: tuple[float, float], ys: tuple[float, float],
                rcs_m2: tuple[float, float], keep_out_m: float = 1.2) -> tuple[Scatterer, ...]:
    out: list[Scatterer] = []
    while len(out) < count:
        x, y = rng.uniform(*xs), rng.uniform(*ys)
        if np.hypot(x, y) < keep_out_m:          # nothing metal right on the robot
            continue
        sigma = rng.uniform(*rcs_m2)
        phase = rng.uniform(0, 2 * np.pi)
        out.append(Scatterer((float(x), float(y), 0.0), complex(np.sqrt(sigma / (4 * np.pi)) * np.exp(1j * phase))))
    return tuple(out)


# Background drift: walking speed and human RCS at UHF (module docstring).
WALKING_SPEED_M_S = 1.0
HUMAN_RCS_M2 = 0.5


def _walkers(rng: np.random.Generator, count: int, xs: tuple[float, float], ys: tuple[float, float],
             speed_m_s: float = WALKING_SPEED_M_S, rcs_m2: float = HUMAN_RCS_M2) -> tuple[Walker, ...]:
    out: list[Walker] = []
    for _ in range(count):
        heading = rng.uniform(0, 2 * np.pi)
        out.append(Walker(
            (float(rng.uniform(*xs)), float(rng.uniform(*ys)), 0.0),
            (speed_m_s * float(np.cos(heading)), speed_m_s * float(np.sin(heading)), 0.0),
            complex(np.sqrt(rcs_m2 / (4 * np.pi)) * np.exp(1j * rng.uniform(0, 2 * np.pi))),
        ))
    return tuple(out)


# The array on the robot, 0.5 m above the floor (a typical mobile-robot deck height).
ARRAY_HEIGHT_M = 0.5


def make_scene(name: str, *, seed: int = 0) -> Scene:
    """A named scene with realistic defaults; ``seed`` draws scatterer and walker placement.

    outdoor: open ground (medium-dry earth 0.5 m below the array), one passer-by.
    room / nlos: a 12.4 m x 8.2 m concrete hall, x in [-6.2, 6.2], y in [-1.8, 6.4]: wider than a
      6 x 8 m room because the far range (6 m at +-70 deg reaches |x| = 5.64 m) must fit inside;
      4 metal scatterers, concrete floor, 2 people; nlos adds a 15 dB obstacle on the LOS ray.
    corridor: 2.4 m wide (x in [-1.2, 1.2]), 40 m long, the robot looking along it; only directions
      with |x| < 1.2 m fit (at 6 m, |theta| < 11.5 deg); see `Scene.inside`.
    """
    rng = np.random.default_rng([seed, SCENE_NAMES.index(name) if name in SCENE_NAMES else 99])
    if name == "outdoor":
        return Scene(
            name, floor=Floor(ARRAY_HEIGHT_M, MEDIUM_DRY_GROUND),
            people=_walkers(rng, 1, (-8.0, 8.0), (3.0, 12.0)),
            bounds_m=((-30.0, 30.0), (-30.0, 30.0)),
            description="open ground, no walls; one passer-by",
        )
    if name in ("room", "nlos"):
        # 12.4 m x 8.2 m hall: the far range (6 m at +-70 deg reaches |x| = 5.64 m) must fit inside.
        x0, x1, y0, y1 = -6.2, 6.2, -1.8, 6.4
        return Scene(
            name, walls=_walls_box(x0, x1, y0, y1), wall_order=2,
            floor=Floor(ARRAY_HEIGHT_M, CONCRETE),
            scatterers=_scatterers(rng, 4, (x0 + 0.3, x1 - 0.3), (y0 + 0.3, y1 - 0.3), (1.0, 3.0)),
            people=_walkers(rng, 2, (x0 + 0.5, x1 - 0.5), (y0 + 0.5, y1 - 0.5)),
            # nlos: an obstacle (box, cabinet, person) next to the tag shadows its LOS ray only;
            # knife-edge diffraction around a ~0.5 m body at 1 GHz costs ~15 dB.
            los_loss_db=15.0 if name == "nlos" else 0.0,
            bounds_m=((x0, x1), (y0, y1)),
            description="concrete hall, 4 metal scatterers, 2 people" + (", LOS blocked" if name == "nlos" else ""),
        )
    if name == "corridor":
        # 2.4 m wide, 40 m long concrete corridor; the robot in its middle looks along it (+y).
        x0, x1 = -1.2, 1.2
        return Scene(
            name, walls=_walls_box(x0, x1, -10.0, 30.0)[:2], wall_order=2,
            floor=Floor(ARRAY_HEIGHT_M, CONCRETE),
            scatterers=_scatterers(rng, 2, (x0 + 0.05, x1 - 0.05), (2.0, 12.0), (0.3, 1.0)),
            people=_walkers(rng, 2, (x0 + 0.4, x1 - 0.4), (1.0, 15.0)),
            bounds_m=((x0, x1), (-10.0, 30.0)),
            description="2.4 m concrete corridor, second-order wall images, door frames, 2 people",
        )
    raise PoloError(f"unknown scene {name!r}; choose one of: {', '.join(SCENE_NAMES)}")
