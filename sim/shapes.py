"""Objects of the synthetic world built from primitives, in their own frame.

An object's frame: origin on the surface it stands on, below its centre; z up; x is its "front".
Each builder returns a :class:`Shape` (its primitives and its bounding extents). Sizes follow the
artifact catalogue :mod:`edge.artifacts` (the SubT artifact specifications); colours start from
the catalogue's and are jittered per instance (lighting underground is never white).

Artifacts: backpack, drill (an L: barrel over a grip and battery), fire extinguisher (cylinder,
shoulder, valve head, lever, hose), helmet (half-ellipsoid dome, brim, headlamp), cube (box with
label panels), rope (a coil of loops of capsules), survivor (a seated mannequin in a hi-vis jacket
with retro-reflective stripes, leaning back, or fallen on its side).
Distractors (false-positive bait in the artifacts' colours, never labelled): traffic cone, blue
tarp over a pile, barrels (yellow, blue, red), white boxes, red toolbox, orange bucket, hose coil.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from edge.artifacts import ARTIFACTS, artifact

# ---- colours and rotations ---------------------------------------------------------------------


def srgb_to_linear(bgr) -> np.ndarray:
    """sRGB-encoded 0..255 (any channel order) -> linear 0..1 (the renderer works in linear light)."""
    c = np.asarray(bgr, dtype=np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_to(axis) -> np.ndarray:
    """A rotation whose local z axis is ``axis`` (for cylinders and capsules between two points)."""
    z = np.asarray(axis, dtype=np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


_I3 = np.eye(3)


class Prim(NamedTuple):
    """One primitive in an object's frame. ``params`` by kind (all metres):
    box (hx, hy, hz) half extents; ellipsoid / dome (rx, ry, rz) radii (a dome is the z >= 0
    half); cylinder / capsule (r, h) radius and half length along local z; cone (r_bottom, r_top,
    h) on z in [-h, h]. ``color`` is linear BGR albedo (radiance when ``emit`` > 0)."""

    kind: str
    center: np.ndarray
    R: np.ndarray
    params: tuple
    color: np.ndarray
    shine: float = 0.0
    exponent: float = 16.0
    emit: float = 0.0
    texture: float = 0.0  # rock texture strength (albedo contrast and bump of the wall noise)

    def half_extents(self) -> np.ndarray:
        """Half extents of a box about the primitive's centre that holds it (its bounding sphere
        radius is their norm)."""
        lo, hi = self.local_bounds()
        return np.maximum(-lo, hi)

    def local_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of its tight axis-aligned box in its own frame."""
        k, p = self.kind, self.params
        if k in ("box", "ellipsoid"):
            h = np.array(p[:3], dtype=np.float64)
            return -h, h
        if k == "dome":  # the z >= 0 half of an ellipsoid
            return np.array([-p[0], -p[1], 0.0]), np.array([p[0], p[1], p[2]], dtype=np.float64)
        if k == "cylinder":
            h = np.array([p[0], p[0], p[1]], dtype=np.float64)
            return -h, h
        if k == "capsule":
            h = np.array([p[0], p[0], p[1] + p[0]], dtype=np.float64)
            return -h, h
        if k == "cone":
            r = max(p[0], p[1])
            h = np.array([r, r, p[2]], dtype=np.float64)
            return -h, h
        raise ValueError(f"unknown primitive kind {k!r}")

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of its axis-aligned box in the parent frame."""
        lo, hi = self.local_bounds()
        c = (lo + hi) / 2
        h = np.abs(self.R) @ ((hi - lo) / 2)
        m = self.center + self.R @ c
        return m - h, m + h

    def transformed(self, R: np.ndarray, t: np.ndarray) -> "Prim":
        return self._replace(center=R @ self.center + t, R=R @ self.R)


def prim(kind, center, params, color, R=None, shine=0.0, exponent=16.0, emit=0.0, texture=0.0) -> Prim:
    return Prim(kind, np.asarray(center, dtype=np.float64), _I3 if R is None else np.asarray(R, dtype=np.float64),
                tuple(float(v) for v in params), np.asarray(color, dtype=np.float64), float(shine), float(exponent),
                float(emit), float(texture))


def capsule_between(p0, p1, r, color, **kw) -> Prim:
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    axis = p1 - p0
    return prim("capsule", (p0 + p1) / 2, (r, np.linalg.norm(axis) / 2), color, R=rot_to(axis), **kw)


def cylinder_between(p0, p1, r, color, **kw) -> Prim:
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    axis = p1 - p0
    return prim("cylinder", (p0 + p1) / 2, (r, np.linalg.norm(axis) / 2), color, R=rot_to(axis), **kw)


@dataclass(frozen=True)
class Shape:
    """Primitives in the object's frame, settled on z = 0; ``lo``/``hi`` its axis-aligned box."""

    prims: tuple[Prim, ...]
    lo: np.ndarray
    hi: np.ndarray

    @property
    def extents(self) -> np.ndarray:
        return self.hi - self.lo

    @property
    def center(self) -> np.ndarray:
        return (self.lo + self.hi) / 2


def settle(prims, R=None) -> Shape:
    """Rotate the primitives by R (about the origin), then move them so the lowest point is on
    z = 0 and the footprint is centred on the origin."""
    R = _I3 if R is None else R
    ps = [p.transformed(R, np.zeros(3)) for p in prims]
    lo = np.min([p.bounds()[0] for p in ps], axis=0)
    hi = np.max([p.bounds()[1] for p in ps], axis=0)
    shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    ps = [p._replace(center=p.center + shift) for p in ps]
    return Shape(tuple(ps), lo + shift, hi + shift)


def jitter(rng, bgr_srgb, amount=0.08, bright=0.15) -> np.ndarray:
    """A catalogue colour (sRGB 0..255) as a linear albedo, jittered per channel and in brightness."""
    c = srgb_to_linear(bgr_srgb)
    c = c * (1.0 + amount * rng.uniform(-1, 1, 3)) * (1.0 + bright * rng.uniform(-1, 1))
    return np.clip(c, 0.003, 0.95)


# ---- artifacts ------------------------------------------------------------------------------------


def backpack(rng) -> Shape:
    a = artifact("backpack")
    main = jitter(rng, a.colors_bgr[0])
    trim = jitter(rng, a.colors_bgr[1])
    pocket = main * rng.uniform(0.7, 1.0)
    ps = [
        prim("box", (0, 0, 0.205), (0.09, 0.165, 0.185), main),
        prim("ellipsoid", (0, 0, 0.385), (0.09, 0.16, 0.065), main),
        prim("box", (0.112, 0, 0.15), (0.025, 0.125, 0.105), pocket),
        prim("box", (-0.101, 0.08, 0.23), (0.012, 0.026, 0.16), trim),
        prim("box", (-0.101, -0.08, 0.23), (0.012, 0.026, 0.16), trim),
        prim("box", (0, 0, 0.018), (0.095, 0.168, 0.018), trim),
        prim("box", (0, 0, 0.452), (0.012, 0.05, 0.006), trim),
    ]
    R = rot_y(-math.pi / 2) if rng.random() < 0.3 else None  # lying on its back
    return settle(ps, R)


def drill(rng) -> Shape:
    a = artifact("drill")
    body = jitter(rng, a.colors_bgr[0])
    black = jitter(rng, a.colors_bgr[1])
    ry = rot_y(math.pi / 2)
    ps = [
        prim("cylinder", (0.03, 0, 0.2), (0.038, 0.1), body, R=ry),
        prim("ellipsoid", (-0.075, 0, 0.2), (0.04, 0.042, 0.046), body),
        prim("cylinder", (0.148, 0, 0.2), (0.018, 0.02, 0), black, R=ry, shine=0.3),
        prim("box", (-0.035, 0, 0.11), (0.024, 0.021, 0.075), black, R=rot_y(0.18)),
        prim("box", (-0.03, 0, 0.027), (0.065, 0.045, 0.027), black),
        prim("box", (-0.03, 0, 0.06), (0.05, 0.04, 0.006), body),
    ]
    R = rot_x(math.pi / 2) if rng.random() < 0.4 else None  # lying on its side
    return settle(ps, R)


def fire_extinguisher(rng) -> Shape:
    a = artifact("fire_extinguisher")
    red = jitter(rng, a.colors_bgr[0])
    black = jitter(rng, a.colors_bgr[1])
    label = jitter(rng, (225, 230, 230))
    ps = [
        prim("cylinder", (0, 0, 0.205), (0.076, 0.205), red, shine=0.25, exponent=24),
        prim("ellipsoid", (0, 0, 0.41), (0.076, 0.076, 0.045), red, shine=0.25, exponent=24),
        prim("cylinder", (0, 0, 0.47), (0.02, 0.03, 0), black, shine=0.3),
        prim("box", (0.03, 0, 0.505), (0.055, 0.012, 0.008), black, R=rot_y(-0.15), shine=0.3),
        prim("box", (0.025, 0, 0.53), (0.05, 0.01, 0.006), black, R=rot_y(0.1), shine=0.3),
        capsule_between((0.02, 0.0, 0.47), (0.09, 0.0, 0.25), 0.011, black),
        prim("box", (0.072, 0, 0.22), (0.008, 0.045, 0.065), label),
    ]
    R = rot_x(math.pi / 2) if rng.random() < 0.25 else None
    return settle(ps, R)


def helmet(rng) -> Shape:
    a = artifact("helmet")
    shell = jitter(rng, a.colors_bgr[0], bright=0.1)
    brim = jitter(rng, a.colors_bgr[1], bright=0.1)
    black = jitter(rng, (30, 30, 30))
    ps = [
        prim("dome", (0, 0, 0.012), (0.13, 0.105, 0.145), shell, shine=0.35, exponent=20),
        prim("ellipsoid", (0.02, 0, 0.012), (0.15, 0.115, 0.012), brim),
        prim("box", (0.128, 0, 0.085), (0.014, 0.028, 0.02), black, shine=0.4),
        prim("box", (0.0, 0, 0.153), (0.09, 0.012, 0.006), brim),
    ]
    u = rng.random()
    R = rot_x(math.pi) if u < 0.15 else rot_x(math.pi / 2) if u < 0.35 else None
    return settle(ps, R)


def cube(rng) -> Shape:
    a = artifact("cube")
    main = jitter(rng, a.colors_bgr[0])
    panel = jitter(rng, a.colors_bgr[1])
    h = 0.15
    ps = [
        prim("box", (0, 0, h), (h, h, h), main, shine=0.15),
        prim("box", (h + 0.003, 0, h), (0.004, 0.09, 0.09), panel),
        prim("box", (-h - 0.003, 0, h), (0.004, 0.09, 0.09), panel),
        prim("box", (0, h + 0.003, h), (0.09, 0.004, 0.09), panel),
        prim("box", (0, -h - 0.003, h), (0.09, 0.004, 0.09), panel),
        prim("box", (0, 0, 2 * h + 0.003), (0.09, 0.09, 0.004), panel),
    ]
    return settle(ps)


def ring_of_capsules(center, radius, tube, n, colors, rng, tilt=0.0, gap=0.0):
    """A closed ring (torus-like) of ``n`` capsules around local z through ``center``."""
    ps = []
    Rt = rot_x(tilt)
    c = np.asarray(center, dtype=np.float64)
    for i in range(n):
        a0 = 2 * math.pi * i / n
        a1 = 2 * math.pi * (i + 1 - gap) / n
        p0 = c + Rt @ np.array([radius * math.cos(a0), radius * math.sin(a0), 0.0])
        p1 = c + Rt @ np.array([radius * math.cos(a1), radius * math.sin(a1), 0.0])
        ps.append(capsule_between(p0, p1, tube, colors[i % len(colors)]))
    return ps


def rope(rng) -> Shape:
    a = artifact("rope")
    c0 = jitter(rng, a.colors_bgr[0])
    c1 = jitter(rng, a.colors_bgr[1])
    tube = 0.025
    loops = int(rng.integers(2, 4))
    ps = []
    for i in range(loops):
        r = 0.215 - 0.012 * i + rng.uniform(-0.01, 0.01)
        off = rng.uniform(-0.015, 0.015, 2)
        ps += ring_of_capsules((off[0], off[1], tube + 1.4 * tube * i), r, tube, 10, (c0, c1), rng,
                               tilt=rng.uniform(-0.03, 0.03))
    # the loose end
    ang = rng.uniform(0, 2 * math.pi)
    p0 = np.array([0.2 * math.cos(ang), 0.2 * math.sin(ang), tube])
    p1 = p0 + np.array([0.12 * math.cos(ang + 0.5), 0.12 * math.sin(ang + 0.5), 0.0])
    ps.append(capsule_between(p0, p1, tube, c0))
    return settle(ps)


def survivor(rng) -> Shape:
    """A seated mannequin, knees drawn up, hands on the knees, leaning back a little; 20 % fallen
    on a side. About 1.0 m tall, 0.6 m wide, 0.55 m deep (the catalogue's 1.10 x 0.60 x 0.50)."""
    a = artifact("survivor")
    jacket = jitter(rng, a.colors_bgr[0])
    trousers = jitter(rng, a.colors_bgr[1])
    skin = jitter(rng, a.colors_bgr[2])
    stripe = jitter(rng, (200, 205, 205), bright=0.05)
    boots = jitter(rng, (25, 25, 25))
    lean = rng.uniform(0.0, 0.15)  # leaning back (rad)
    Rl = rot_y(-lean)
    hip = np.array([0.05, 0.0, 0.12])

    def up(p):  # torso points, leaning back about the hip
        return hip + Rl @ (np.asarray(p, dtype=np.float64) - hip)

    ps = [
        prim("ellipsoid", (0.05, 0, 0.12), (0.13, 0.17, 0.1), trousers),
        prim("ellipsoid", up((0.03, 0, 0.45)), (0.12, 0.18, 0.27), jacket, R=Rl),
        prim("ellipsoid", up((0.03, 0, 0.38)), (0.124, 0.185, 0.022), stripe, R=Rl, shine=1.5, exponent=3),
        prim("ellipsoid", up((0.03, 0, 0.54)), (0.115, 0.172, 0.022), stripe, R=Rl, shine=1.5, exponent=3),
        prim("ellipsoid", up((0.03, 0, 0.86)), (0.1, 0.085, 0.115), skin),
        capsule_between(up((0.03, 0, 0.66)), up((0.03, 0, 0.76)), 0.045, skin),
    ]
    for side in (-1.0, 1.0):
        sh = up((0.03, side * 0.2, 0.65))
        el = np.array([0.17, side * 0.245, 0.42])
        wr = np.array([0.33, side * 0.15, 0.47])
        knee = np.array([0.33, side * 0.12, 0.42])
        ankle = np.array([0.36, side * 0.12, 0.07])
        ps += [
            capsule_between(sh, el, 0.05, jacket),
            capsule_between(el, wr, 0.042, jacket),
            prim("ellipsoid", wr + np.array([0.03, 0, 0.0]), (0.045, 0.03, 0.035), skin),
            capsule_between((0.1, side * 0.1, 0.12), knee, 0.07, trousers),
            capsule_between(knee, ankle, 0.055, trousers),
            prim("ellipsoid", (0.4, side * 0.12, 0.055), (0.08, 0.05, 0.055), boots),
        ]
    R = rot_x(math.pi / 2 * (1 if rng.random() < 0.5 else -1)) if rng.random() < 0.2 else None  # fallen on a side
    return settle(ps, R)


ARTIFACT_BUILDERS = {
    "backpack": backpack,
    "drill": drill,
    "fire_extinguisher": fire_extinguisher,
    "helmet": helmet,
    "cube": cube,
    "rope": rope,
    "survivor": survivor,
}
assert tuple(ARTIFACT_BUILDERS) == tuple(a.name for a in ARTIFACTS)


# ---- distractors ----------------------------------------------------------------------------------


def traffic_cone(rng) -> Shape:
    orange = jitter(rng, (20, 90, 250))
    white = jitter(rng, (230, 230, 230), bright=0.05)
    h = rng.uniform(0.25, 0.36)
    ps = [
        prim("box", (0, 0, 0.015), (0.19, 0.19, 0.015), orange),
        prim("cone", (0, 0, 0.03 + h), (0.16, 0.03, h), orange),
        # the retro-reflective collar: a slightly wider slice of the cone, f = 0.495..0.555 of its height
        prim("cone", (0, 0, 0.03 + 1.05 * h), (0.16 - 0.13 * 0.495 + 0.004, 0.16 - 0.13 * 0.555 + 0.004, 0.06 * h),
             white, shine=1.2, exponent=3),
    ]
    return settle(ps)


def tarp(rng) -> Shape:
    blue = jitter(rng, (185, 95, 25))
    rx, ry, rz = rng.uniform(0.45, 1.0), rng.uniform(0.35, 0.8), rng.uniform(0.2, 0.5)
    ps = [
        prim("dome", (0, 0, 0), (rx, ry, rz), blue, shine=0.2),
        prim("box", (rx * 0.8, 0, 0.008), (rng.uniform(0.2, 0.5), ry * 0.8, 0.008), blue * 0.9, R=rot_z(rng.uniform(-0.4, 0.4))),
    ]
    return settle(ps)


def barrel(rng) -> Shape:
    color = [(20, 200, 235), (170, 80, 20), (30, 30, 190)][int(rng.choice(3, p=[0.55, 0.25, 0.2]))]
    c = jitter(rng, color)
    r, h = 0.29, 0.44
    ps = [
        prim("cylinder", (0, 0, h), (r, h), c, shine=0.2),
        prim("cylinder", (0, 0, 0.3), (r + 0.008, 0.012), c * 0.8),
        prim("cylinder", (0, 0, 0.58), (r + 0.008, 0.012), c * 0.8),
        prim("cylinder", (0, 0, 2 * h + 0.004), (r - 0.02, 0.004), c * 0.7),
    ]
    R = rot_x(math.pi / 2) if rng.random() < 0.2 else None
    return settle(ps, R)


def white_box(rng) -> Shape:
    c = jitter(rng, (222, 226, 228), bright=0.1)
    hx, hy, hz = rng.uniform(0.12, 0.32, 3)
    ps = [prim("box", (0, 0, hz), (hx, hy, hz), c)]
    if rng.random() < 0.5:
        ps.append(prim("box", (0, 0, 2 * hz + 0.003), (hx * 0.9, 0.02, 0.003), jitter(rng, (60, 60, 60))))
    return settle(ps)


def toolbox(rng) -> Shape:
    red = jitter(rng, (30, 35, 205))
    black = jitter(rng, (30, 30, 30))
    ps = [
        prim("box", (0, 0, 0.11), (0.25, 0.11, 0.11), red, shine=0.3),
        prim("box", (0, 0, 0.235), (0.12, 0.015, 0.015), black),
        prim("box", (0, 0, 0.2205), (0.252, 0.112, 0.006), black),
    ]
    return settle(ps)


def bucket(rng) -> Shape:
    c = jitter(rng, [(10, 110, 240), (20, 60, 230), (20, 200, 235)][int(rng.integers(3))])
    ps = [
        prim("cone", (0, 0, 0.18), (0.12, 0.15, 0.18), c, shine=0.2),
        prim("cylinder", (0, 0, 0.355), (0.152, 0.006), c * 0.8),
    ]
    return settle(ps)


def hose_coil(rng) -> Shape:
    c = jitter(rng, [(20, 200, 235), (20, 90, 250), (30, 30, 200), (40, 40, 40)][int(rng.integers(4))])
    ps = []
    for i in range(int(rng.integers(2, 4))):
        ps += ring_of_capsules((0, 0, 0.03 + 0.05 * i), 0.25 - 0.01 * i, 0.025, 10, (c, c * 0.85), rng)
    return settle(ps)


DISTRACTOR_BUILDERS = {
    "cone": traffic_cone,
    "tarp": tarp,
    "barrel": barrel,
    "white_box": white_box,
    "toolbox": toolbox,
    "bucket": bucket,
    "hose_coil": hose_coil,
}


# ---- clutter ---------------------------------------------------------------------------------------


def rock(rng, size: float, color) -> Shape:
    """An irregular rock: one or two ellipsoids, partly sunk into the floor."""
    c = np.clip(np.asarray(color) * rng.uniform(0.6, 1.3) * (1 + 0.1 * rng.uniform(-1, 1, 3)), 0.005, 0.8)
    r = size * np.array([1.0, rng.uniform(0.55, 1.0), rng.uniform(0.35, 0.8)])
    R = rot_z(rng.uniform(0, 2 * math.pi)) @ rot_x(rng.uniform(-0.3, 0.3))
    tx = rng.uniform(0.3, 0.6)
    ps = [prim("ellipsoid", (0, 0, 0), r, c, R=R, texture=tx)]
    if rng.random() < 0.5:
        r2 = r * rng.uniform(0.4, 0.7)
        off = R @ np.array([r[0] * 0.6, 0.0, r[2] * 0.3])
        ps.append(prim("ellipsoid", off, r2, c * rng.uniform(0.8, 1.1), R=R @ rot_z(rng.uniform(-1, 1)), texture=tx))
    sh = settle(ps)
    sink = sh.extents[2] * rng.uniform(0.15, 0.4)
    ps = [p._replace(center=p.center - np.array([0, 0, sink])) for p in sh.prims]
    return Shape(tuple(ps), sh.lo - np.array([0, 0, sink]), sh.hi - np.array([0, 0, sink]))


def plank(rng) -> Shape:
    c = jitter(rng, (60, 95, 130))
    L = rng.uniform(0.6, 1.6)
    return settle([prim("box", (0, 0, 0.02), (L / 2, 0.06, 0.02), c)], rot_z(rng.uniform(0, math.pi)))


def pillar(rng, height: float, color) -> Shape:
    c = np.clip(np.asarray(color) * rng.uniform(0.8, 1.2), 0.005, 0.8)
    hx, hy = rng.uniform(0.3, 0.8), rng.uniform(0.3, 0.8)
    return settle([prim("box", (0, 0, height / 2), (hx, hy, height / 2), c, texture=0.4)])


def timber_post(rng, height: float) -> Shape:
    c = jitter(rng, (55, 85, 115))
    return settle([prim("cylinder", (0, 0, height / 2), (rng.uniform(0.1, 0.15), height / 2), c)])


def ledge(rng, height: float, depth: float, length: float, color) -> Shape:
    """A rock shelf against a wall: a box from the floor up to ``height``; objects go on top.
    x is its depth (out of the wall), y its length along the wall."""
    c = np.clip(np.asarray(color) * rng.uniform(0.8, 1.15), 0.005, 0.8)
    return settle([prim("box", (0, 0, height / 2), (depth / 2, length / 2, height / 2), c, texture=0.45)])


def lamp(color, power: float) -> Shape:
    """A small glowing fixture; the light itself is a world lamp at its position."""
    return settle([prim("ellipsoid", (0, 0, 0.06), (0.08, 0.08, 0.06), np.asarray(color) * 8.0 * power, emit=1.0)])
