"""The random world generator: everything that draws random numbers to build a
:class:`sim.world.World`. :func:`passage` draws a centreline with turns and a rough drift or cave
cross-section; :func:`place_object` fits a shape on the floor, against a wall or on a new rock
ledge at an arc length (checking footprints against the objects already there); :func:`dress`
adds the clutter (rocks, debris, ledges, pillars and timber posts, rails, pipes, ducts, mine
lamps); :func:`make_world` combines them with the seven artifact classes and the distractors in
the artifacts' colours, a pure function of its seed and arguments. The data model and the
geometric queries are :mod:`sim.world`.
"""

from __future__ import annotations

import math

import numpy as np

from edge.artifacts import ARTIFACTS, NAMES
from sim import kernels as G
from sim import shapes as S
from sim.world import KINDS, World, WorldObject

PLACEMENTS = ("floor", "wall", "ledge")

# Rock palettes (sRGB BGR) for walls; the floor is a darker, browner mix.
_ROCKS = ((110, 112, 115), (80, 105, 135), (62, 64, 68), (70, 85, 125), (150, 160, 170), (60, 110, 150), (95, 100, 100))
_DIRT = (70, 85, 100)


def passage(rng, kind: str, length_m: float, turns: bool = True, rough: bool = True):
    """Centreline points and cross-section parameters of a random passage."""
    pts = [np.zeros(2)]
    heading = 0.0
    total = 0.0
    while total < length_m:
        L = rng.uniform(10.0, 24.0) if kind == "tunnel" else rng.uniform(8.0, 16.0)
        L = min(L, length_m - total) if length_m - total > 8.0 else L
        if turns and len(pts) > 1 and rng.random() < (0.55 if kind == "tunnel" else 0.8):
            heading += float(np.clip(rng.normal(0.0, math.radians(20)), -math.radians(35), math.radians(35)))
        pts.append(pts[-1] + L * np.array([math.cos(heading), math.sin(heading)]))
        total += L
    sec = np.zeros(G.NSEC)
    wall = S.srgb_to_linear(_ROCKS[int(rng.integers(len(_ROCKS)))]) * rng.uniform(0.7, 1.2)
    floor = (0.55 * wall + 0.45 * S.srgb_to_linear(_DIRT)) * rng.uniform(0.6, 1.0)
    sec[G.SEC_ICELL] = 1.0 / 0.05  # 5 cm cells: the table spans 51.2 m x 12.8 m
    sec[G.SEC_SOFF] = rng.uniform(0, 51.2)
    sec[G.SEC_UOFF] = rng.uniform(0, 12.8)
    sec[G.SEC_ALBC] = rng.uniform(0.2, 0.45)
    sec[G.SEC_BUMP] = rng.uniform(0.2, 1.0)
    if kind == "tunnel":
        sec[G.SEC_KIND] = 0
        sec[G.SEC_A] = rng.uniform(1.6, 2.5)
        sec[G.SEC_HW] = rng.uniform(2.4, 3.4)
        sec[G.SEC_B] = 0.0 if rng.random() < 0.5 else rng.uniform(0.5, 1.3)
        sec[G.SEC_WAMP] = rng.uniform(0.04, 0.12) if rough else 0.0
        sec[G.SEC_FAMP] = rng.uniform(0.01, 0.03) if rough else 0.0
    else:
        r0 = rng.uniform(2.0, 3.2)
        sec[G.SEC_KIND] = 1
        sec[G.SEC_A] = r0
        sec[G.SEC_HW] = r0 * rng.uniform(0.35, 0.55)
        sec[G.SEC_PAMP] = rng.uniform(0.08, 0.18) if rough else 0.0
        sec[G.SEC_PICELL] = 1.0 / 0.1
        sec[G.SEC_POFF] = rng.uniform(0, 102.4)
        sec[G.SEC_WAMP] = rng.uniform(0.12, 0.3) if rough else 0.0
        sec[G.SEC_FAMP] = rng.uniform(0.02, 0.05) if rough else 0.0
    if not rough:
        sec[G.SEC_BUMP] = 0.0
    sec[G.SEC_WALL : G.SEC_WALL + 3] = np.clip(wall, 0.01, 0.7)
    sec[G.SEC_FLOOR : G.SEC_FLOOR + 3] = np.clip(floor, 0.01, 0.6)
    return np.array(pts), sec


def _footprint_free(world: World, xy, r) -> bool:
    fp = world._fp
    if not len(fp):
        return True
    d = np.hypot(fp[:, 0] - xy[0], fp[:, 1] - xy[1])
    return bool(np.all((fp[:, 2] <= 0) | (d >= r + fp[:, 2])))


def place_object(world: World, rng, shape: S.Shape, role: str, name: str, cls: int, s: float,
                 placement: str, side: int | None = None, lateral: float | None = None,
                 check_free: bool = True) -> WorldObject | None:
    """Put ``shape`` at arc length ``s``: on the floor (at ``lateral`` or anywhere across it),
    against the wall on ``side``, or on a new rock ledge there. None if it does not fit."""
    if placement not in PLACEMENTS:
        raise ValueError(f"unknown placement {placement!r}")
    if not (1.0 <= s <= world.length - 1.0):
        return None
    side = side if side is not None else (1 if rng.random() < 0.5 else -1)
    p0, f, l = world.frame_at(s)
    heading = math.atan2(f[1], f[0])
    ext = shape.extents
    r_fp = float(np.hypot(ext[0], ext[1]) / 2)
    margin = world.sec[G.SEC_WAMP] + 0.03
    if placement == "floor":
        room_l = world.floor_half_width(s, 1, ext[2]) - r_fp - margin
        room_r = world.floor_half_width(s, -1, ext[2]) - r_fp - margin
        if room_l + room_r <= 0:
            return None
        y = float(np.clip(lateral, -room_r, room_l)) if lateral is not None else rng.uniform(-room_r, room_l)
        base = p0 + y * l
        yaw = rng.uniform(-math.pi, math.pi)
        if check_free and not _footprint_free(world, base[:2], r_fp):
            return None
        return world.add_object(shape, role, name, cls, base, yaw, "floor")
    # facing out of the wall: the object's +x points to the passage axis
    yaw = heading + (-math.pi / 2 if side > 0 else math.pi / 2) + rng.uniform(-0.35, 0.35)
    if placement == "wall":
        room = world.floor_half_width(s, side, ext[2]) - ext[0] / 2 - margin
        if room <= 0.2:
            return None
        base = p0 + side * room * l
        if check_free and not _footprint_free(world, base[:2], r_fp):
            return None
        return world.add_object(shape, role, name, cls, base, yaw, "wall")
    # ledge: a rock shelf against the wall, the object on top
    h = rng.uniform(0.35, 1.2)
    depth = max(ext[0], ext[1]) + rng.uniform(0.15, 0.4)
    length = max(ext[0], ext[1]) + rng.uniform(0.3, 0.9)
    shelf = S.ledge(rng, h, depth, length, world.sec[G.SEC_WALL : G.SEC_WALL + 3])
    room = world.floor_half_width(s, side, h + ext[2]) - depth / 2 - margin
    if room <= 0.3:
        return None
    base = p0 + side * room * l
    if check_free and not _footprint_free(world, base[:2], math.hypot(depth, length) / 2):
        return None
    world.add_object(shelf, "clutter", "ledge", -1, base, heading + (math.pi / 2 if side > 0 else -math.pi / 2), "floor")
    top = base + np.array([0.0, 0.0, h])
    return world.add_object(shape, role, name, cls, top, yaw, "ledge")


def dress(world: World, rng, clutter: float = 1.0, lamps: bool | None = None,
          s_range: tuple[float, float] | None = None) -> None:
    """Add clutter over ``s_range``: rocks, debris, ledges, pillars/timbers, rails, pipes, lamps."""
    lo, hi = s_range or (0.5, world.length - 0.5)
    span = max(hi - lo, 0.0)
    wall_col = world.sec[G.SEC_WALL : G.SEC_WALL + 3]
    tunnel = world.kind == "tunnel"
    hw = world.sec[G.SEC_HW]
    # rails and sleepers (drifts)
    if tunnel and rng.random() < 0.4 * min(clutter, 1.5):
        off = rng.uniform(-0.3, 0.3) * world.half_width
        steel = S.srgb_to_linear((70, 70, 75))
        s = lo
        # short pieces: a primitive's bounding sphere should not cover half the image (total tile
        # coverage grows with the piece length); grouped in objects of 4 m along a straight part
        wood = S.srgb_to_linear((40, 60, 80))
        while s < hi - 0.5:
            p, f, l = world.frame_at(s)
            yaw = math.atan2(f[1], f[0])
            run = min(4.0, hi - 0.5 - s, world.seg[int(world.locate(p)[2]), G.SEG_S0] + world.seg[int(world.locate(p)[2]), G.SEG_LEN] - s)
            n = max(int(run / 0.5), 1)
            prims = []
            for i in range(n):
                x = 0.25 + 0.5 * i
                for gauge in (-0.3, 0.3):
                    prims.append(S.prim("box", (x, off + gauge, 0.05), (0.25, 0.03, 0.05), steel, shine=0.6, exponent=30))
                if i % 4 == 0:
                    prims.append(S.prim("box", (x, off, 0.03), (0.09, 0.5, 0.03), wood))
            sh = S.Shape(tuple(prims), np.array([0.0, off - 0.5, 0.0]), np.array([0.5 * n, off + 0.5, 0.1]))
            world.add_object(sh, "clutter", "rail", -1, p, yaw)
            s += 0.5 * n
    # pipes along a wall (some red/orange: those are distractors)
    if rng.random() < (0.5 if tunnel else 0.1) * min(clutter, 1.5):
        side = 1 if rng.random() < 0.5 else -1
        z = rng.uniform(1.2, min(2.4, hw - 0.3)) if tunnel else rng.uniform(0.8, 1.4)
        r = rng.uniform(0.04, 0.14)
        bait = rng.random() < 0.4
        col = S.srgb_to_linear([(30, 30, 190), (20, 90, 240), (60, 60, 60), (120, 120, 120)][int(rng.integers(4)) if not bait else int(rng.integers(2))])
        s = lo
        while s < hi - 1.0:
            room = world.wall_offset(s + 0.5, side, z) - r - world.sec[G.SEC_WAMP] - 0.03
            p, f, l = world.frame_at(s + 0.5)
            sh = S.settle([S.prim("cylinder", (0, 0, 0), (r, 0.5), col, R=S.rot_y(math.pi / 2), shine=0.3)])
            base = p + side * room * l + np.array([0.0, 0.0, z - r])
            world.add_object(sh, "distractor" if bait else "clutter", "pipe", -1, base, math.atan2(f[1], f[0]))
            s += 1.0
    # a ventilation duct under the roof (yellow: bait)
    if tunnel and rng.random() < 0.25 * min(clutter, 1.5):
        col = S.srgb_to_linear((30, 190, 225))
        r = rng.uniform(0.25, 0.4)
        side = 1 if rng.random() < 0.5 else -1
        s = lo
        while s < hi - 1.0:
            p, f, l = world.frame_at(s + 0.5)
            z = hw - r - 0.1 + (world.sec[G.SEC_B] * 0.5 if world.sec[G.SEC_B] > 0 else 0.0)
            lat = side * (world.half_width - r - 0.3) * 0.6
            sh = S.settle([S.prim("cylinder", (0, 0, 0), (r, 0.5), col, R=S.rot_y(math.pi / 2))])
            world.add_object(sh, "distractor", "duct", -1, p + lat * l + np.array([0, 0, z - r]), math.atan2(f[1], f[0]))
            s += 1.0
    # rocks, debris, pillars, timber posts, empty ledges
    n_rocks = int(rng.poisson(span * 0.35 * clutter))
    for _ in range(n_rocks):
        s = rng.uniform(lo, hi)
        size = float(np.clip(rng.lognormal(math.log(0.25), 0.6), 0.08, 0.9))
        sh = S.rock(rng, size, wall_col)
        near_wall = rng.random() < 0.7
        if near_wall:
            place_object(world, rng, sh, "clutter", "rock", -1, s, "wall", check_free=False)
        else:
            place_object(world, rng, sh, "clutter", "rock", -1, s, "floor", check_free=True)
    for _ in range(int(rng.poisson(span * 0.06 * clutter))):
        place_object(world, rng, S.plank(rng), "clutter", "plank", -1, rng.uniform(lo, hi), "floor", check_free=True)
    if tunnel and rng.random() < 0.3 * min(clutter, 1.0):
        for s in np.arange(lo + rng.uniform(2, 8), hi - 2, rng.uniform(8, 20)):
            sh = S.pillar(rng, hw + (world.sec[G.SEC_B] if world.sec[G.SEC_B] > 0 else 0.0), wall_col)
            lat = rng.choice([-1, 1]) * rng.uniform(0.0, 0.5) * world.half_width
            place_object(world, rng, sh, "clutter", "pillar", -1, float(s), "floor", lateral=lat)
    if tunnel and rng.random() < 0.3 * min(clutter, 1.0):
        for s in np.arange(lo + rng.uniform(1, 4), hi - 1, rng.uniform(3, 6)):
            for side in (-1, 1):
                place_object(world, rng, S.timber_post(rng, hw), "clutter", "timber", -1, float(s), "wall",
                             side=side, check_free=False)
    for _ in range(int(rng.poisson(span * 0.02 * clutter))):
        h = rng.uniform(0.3, 1.0)
        sh = S.ledge(rng, h, rng.uniform(0.4, 0.8), rng.uniform(0.8, 2.0), wall_col)
        place_object(world, rng, sh, "clutter", "ledge", -1, rng.uniform(lo, hi), "wall")
    # mine lamps: a glowing fixture high on a wall and a point light
    if lamps is None:
        lamps = rng.random() < (0.35 if tunnel else 0.1) * min(clutter, 1.0)
    if lamps:
        warm = rng.random() < 0.5
        col = np.array([0.35, 0.7, 1.0]) if warm else np.array([1.0, 0.95, 0.9])
        for s in np.arange(lo + rng.uniform(3, 15), hi - 1, rng.uniform(12, 30)):
            side = 1 if rng.random() < 0.5 else -1
            z = min(hw - 0.2, 2.2) if tunnel else world.sec[G.SEC_HW] + 0.5
            room = world.wall_offset(float(s), side, z) - 0.2 - world.sec[G.SEC_WAMP]
            p, f, l = world.frame_at(float(s))
            pos = p + side * room * l + np.array([0.0, 0.0, z])
            power = rng.uniform(1.0, 4.0)
            fixture = world.add_object(S.lamp(col, power), "clutter", "lamp", -1, pos, 0.0)
            world.add_lamp(pos + np.array([0.0, 0.0, 0.06]), col * power, fixture.id)


def make_world(seed=0, kind: str = "tunnel", *, length_m: float = 150.0, n_artifacts: int = 10,
               n_distractors: int = 8, clutter: float = 1.0, lamps: bool | None = None,
               rough: bool = True, turns: bool = True) -> World:
    """A passage with artifacts beside its centreline (ground truth in :attr:`World.artifacts`).

    ``seed``: an int or a ``numpy.random.Generator``; the world is a pure function of it and the
    arguments. Artifacts are spread evenly from 8 m to ``length_m - 8`` m (classes in shuffled
    rounds of the seven), on the floor (50 %), against a wall (30 %) or on a ledge (20 %).
    """
    if kind not in KINDS:
        raise ValueError(f"unknown world kind {kind!r} (known: {', '.join(KINDS)})")
    if not (20.0 <= length_m <= 5000.0):
        raise ValueError(f"length_m must be within 20..5000 m, got {length_m}")
    if n_artifacts < 0 or n_distractors < 0 or clutter < 0:
        raise ValueError("n_artifacts, n_distractors and clutter must be >= 0")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    pts, sec = passage(rng, kind, length_m, turns=turns, rough=rough)
    world = World(kind, pts, sec, seed=None if isinstance(seed, np.random.Generator) else seed)
    dress(world, rng, clutter=clutter, lamps=lamps)
    L = world.length
    if n_artifacts:
        classes = []
        while len(classes) < n_artifacts:
            classes += list(rng.permutation(len(ARTIFACTS)))
        positions = np.linspace(8.0, max(L - 8.0, 9.0), n_artifacts)
        for cls, s in zip(classes, positions):
            name = NAMES[int(cls)]
            for attempt in range(12):
                shape = S.ARTIFACT_BUILDERS[name](rng)
                placement = str(rng.choice(PLACEMENTS, p=[0.5, 0.3, 0.2]))
                ss = float(s + rng.uniform(-2.0, 2.0) * (1 + attempt * 0.3))
                if place_object(world, rng, shape, "artifact", name, int(cls), ss, placement) is not None:
                    break
    for _ in range(n_distractors):
        name = str(rng.choice(list(S.DISTRACTOR_BUILDERS)))
        for _attempt in range(8):
            shape = S.DISTRACTOR_BUILDERS[name](rng)
            if place_object(world, rng, shape, "distractor", name, -1, rng.uniform(4.0, L - 4.0),
                            str(rng.choice(["floor", "wall"], p=[0.5, 0.5]))) is not None:
                break
    return world


__all__ = ["make_world", "place_object", "dress", "passage", "PLACEMENTS"]
