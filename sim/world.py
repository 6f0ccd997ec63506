"""The synthetic SubT world: a passage (mine drift or cave) with artifacts, distractors and clutter.

``make_world(seed, kind)`` builds a passage along a polyline centreline with turns, then dresses
it: rocks and debris on the floor and along the walls, rock ledges, pillars and timber posts,
rails and pipes (drifts), mine lamps; the seven artifact classes placed on the floor, against the
walls and on ledges; distractors in the artifacts' colours. Every object keeps its ground truth
(:class:`WorldObject`): class, world pose, centre and extents.

World frame: z up, the floor at z = 0, the passage starts at the origin heading +x.
The numba kernels in :mod:`sim.kernels` cast rays against :attr:`World.seg`,
:attr:`World.sec` and the packed primitive table :meth:`World.packed`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from edge.artifacts import ARTIFACTS, NAMES
from sim import kernels as G
from sim import shapes as S
from sim.noise import profile_table, surface_table

KINDS = ("tunnel", "cave")
ROLES = ("artifact", "distractor", "clutter")
PLACEMENTS = ("floor", "wall", "ledge")

# Rock palettes (sRGB BGR) for walls; the floor is a darker, browner mix.
_ROCKS = ((110, 112, 115), (80, 105, 135), (62, 64, 68), (70, 85, 125), (150, 160, 170), (60, 110, 150), (95, 100, 100))
_DIRT = (70, 85, 100)


@dataclass
class WorldObject:
    """Ground truth of one object. ``position`` is the centre of its box in the world (what a
    label's distance is measured to), ``base`` the point it stands on, ``R`` world <- object."""

    id: int
    role: str
    name: str
    cls: int  # artifact class index; -1 for distractors and clutter
    position: np.ndarray
    base: np.ndarray
    yaw: float
    R: np.ndarray
    extents: np.ndarray  # of its box in the object frame (m)
    placement: str
    prim_start: int
    prim_stop: int

    @property
    def radius(self) -> float:
        """Radius of its bounding sphere (about ``position``)."""
        return float(np.linalg.norm(self.extents) / 2)

    def box_corners(self) -> np.ndarray:
        """(8,3) world corners of its box (for projections)."""
        h = self.extents / 2
        c = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64) * h
        return self.position + c @ self.R.T

    def to_dict(self) -> dict:
        return {
            "id": self.id, "role": self.role, "name": self.name, "cls": self.cls,
            "position": [round(float(v), 4) for v in self.position],
            "yaw": round(float(self.yaw), 4), "extents": [round(float(v), 4) for v in self.extents],
            "placement": self.placement,
        }


@dataclass
class Lamp:
    position: np.ndarray
    power_bgr: np.ndarray  # linear radiance scale: irradiance = power / r^2
    object_id: int = -1  # its fixture's object


class World:
    """A passage plus objects. Build it with :func:`make_world`; add objects with
    :meth:`add_object` / :func:`place_object` (the packed primitive table is rebuilt lazily)."""

    def __init__(self, kind: str, points: np.ndarray, sec: np.ndarray, seed=None):
        if kind not in KINDS:
            raise ValueError(f"unknown world kind {kind!r} (known: {', '.join(KINDS)})")
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[0] < 2 or pts.shape[1] != 2:
            raise ValueError("the centreline needs at least two (x, y) points")
        self.kind = kind
        self.seed = seed
        self.points = pts
        self.seg = _segments(pts)
        self.sec = np.asarray(sec, dtype=np.float64)
        self.tex = surface_table()
        self.prof = profile_table()
        self.objects: list[WorldObject] = []
        self.lamps: list[Lamp] = []
        self._prims: list[S.Prim] = []
        self._rows: list[np.ndarray] = []  # each primitive's packed row, made once when it is added
        self._packed = None
        self._fp = np.zeros((0, 3))  # footprints (x, y, radius) for placement checks; radius 0: ignored

    # ---- geometry ----------------------------------------------------------------------------
    @property
    def length(self) -> float:
        return float(self.seg[-1, G.SEG_S0] + self.seg[-1, G.SEG_LEN])

    @property
    def half_width(self) -> float:
        """Nominal half width of the floor (drift) or radius (cave)."""
        return float(self.sec[G.SEC_A])

    def frame_at(self, s: float):
        """(point on the centreline at floor level, forward unit, left unit) at arc length s."""
        s = float(np.clip(s, 0.0, self.length))
        k = int(np.searchsorted(self.seg[:, G.SEG_S0], s, side="right") - 1)
        k = min(max(k, 0), len(self.seg) - 1)
        row = self.seg[k]
        f = row[G.SEG_F : G.SEG_F + 3]
        p = row[G.SEG_A : G.SEG_A + 3] + (s - row[G.SEG_S0]) * f
        return p.copy(), f.copy(), row[G.SEG_L : G.SEG_L + 3].copy()

    def point_at(self, s: float, lateral: float = 0.0, z: float = 0.0) -> np.ndarray:
        p, _, l = self.frame_at(s)
        return p + lateral * l + np.array([0.0, 0.0, z])

    def locate(self, p) -> tuple[float, float, int]:
        """(s, lateral offset, segment) of a world point."""
        p = np.asarray(p, dtype=np.float64)
        k = int(G.find_segment(self.seg, float(p[0]), float(p[1])))
        row = self.seg[k]
        rel = p[:2] - row[G.SEG_A : G.SEG_A + 2]
        x = float(rel @ row[G.SEG_F : G.SEG_F + 2])
        y = float(rel @ row[G.SEG_L : G.SEG_L + 2])
        return float(row[G.SEG_S0] + x), y, k

    def cast(self, origins, dirs, objects: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Distances along rays (N,3)/(N,3) to the first surface, and the object id hit (-1: the
        passage). For sparse queries (placement, tests); renders use the tiled kernels."""
        o = np.ascontiguousarray(np.atleast_2d(origins), dtype=np.float64)
        d = np.ascontiguousarray(np.atleast_2d(dirs), dtype=np.float64)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        if objects:
            ptype, pobj, pf = self.packed()
        else:
            ptype, pobj, pf = _NO_PRIMS
        t, p = G.cast_batch(self.seg, self.sec, self.tex, self.prof, ptype, pf, o, d)
        ids = np.where(p >= 0, pobj[np.maximum(p, 0)] if len(pobj) else -1, -1)
        return t, ids

    def wall_offset(self, s: float, side: int, z: float) -> float:
        """Distance from the centreline to the wall on ``side`` (+1 left, -1 right) at height z."""
        p, f, l = self.frame_at(s)
        o = p + np.array([0.0, 0.0, z])
        t, _ = self.cast(o[None], (side * l)[None], objects=False)
        return float(t[0])

    def floor_half_width(self, s: float, side: int, height: float) -> float:
        """The lateral room on ``side`` for an object up to ``height`` tall (closest wall point)."""
        p, f, l = self.frame_at(s)
        zs = np.array([0.04, height / 2, max(height, 0.05)])
        o = np.repeat(p[None], 3, axis=0)
        o[:, 2] = zs
        t, _ = self.cast(o, np.repeat((side * l)[None], 3, axis=0), objects=False)
        return float(t.min())

    # ---- objects -----------------------------------------------------------------------------
    def add_object(self, shape: S.Shape, role: str, name: str, cls: int, base, yaw: float,
                   placement: str = "floor") -> WorldObject:
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}")
        base = np.asarray(base, dtype=np.float64)
        R = S.rot_z(yaw)
        start = len(self._prims)
        new = [p.transformed(R, base) for p in shape.prims]
        self._prims.extend(new)
        self._rows.extend(_pack_row(p) for p in new)
        obj = WorldObject(
            id=len(self.objects), role=role, name=name, cls=cls,
            position=base + R @ shape.center, base=base, yaw=float(yaw), R=R,
            extents=shape.extents.copy(), placement=placement, prim_start=start, prim_stop=len(self._prims),
        )
        self.objects.append(obj)
        fr = 0.0 if name in _NO_FOOTPRINT else float(np.hypot(*obj.extents[:2]) / 2)
        self._fp = np.vstack([self._fp, [obj.position[0], obj.position[1], fr]])
        self._packed = None
        return obj

    def copy(self) -> "World":
        """An independent copy (objects can be added and removed); geometry arrays are shared."""
        w = object.__new__(World)
        w.__dict__.update(self.__dict__)
        w.objects = list(self.objects)
        w.lamps = list(self.lamps)
        w._prims = list(self._prims)
        w._rows = list(self._rows)
        w._fp = self._fp.copy()
        return w

    def remove_objects(self, ids) -> None:
        """Remove objects (and their primitives and lamps); the others are renumbered in order."""
        drop = {int(i) for i in ids}
        if not drop:
            return
        objs, prims, rows, idmap = [], [], [], {}
        for o in self.objects:
            if o.id in drop:
                continue
            start = len(prims)
            prims.extend(self._prims[o.prim_start : o.prim_stop])
            rows.extend(self._rows[o.prim_start : o.prim_stop])
            idmap[o.id] = len(objs)
            objs.append(replace(o, id=len(objs), prim_start=start, prim_stop=len(prims)))
        self.objects, self._prims, self._rows = objs, prims, rows
        keep = np.array([i for i in range(len(self._fp)) if i not in drop], dtype=np.int64)
        self._fp = self._fp[keep] if len(keep) else np.zeros((0, 3))
        self.lamps = [l if l.object_id < 0 else replace(l, object_id=idmap[l.object_id])
                      for l in self.lamps if l.object_id < 0 or l.object_id in idmap]
        self._packed = None

    def truncate(self, n_objects: int) -> None:
        """Remove the objects added after the first ``n_objects``."""
        if not (0 <= n_objects <= len(self.objects)):
            raise ValueError(f"n_objects must be within 0..{len(self.objects)}")
        self.remove_objects(range(n_objects, len(self.objects)))

    def add_lamp(self, position, power_bgr, object_id: int = -1) -> None:
        self.lamps.append(Lamp(np.asarray(position, dtype=np.float64), np.asarray(power_bgr, dtype=np.float64),
                               int(object_id)))

    @property
    def artifacts(self) -> list[WorldObject]:
        return [o for o in self.objects if o.role == "artifact"]

    @property
    def distractors(self) -> list[WorldObject]:
        return [o for o in self.objects if o.role == "distractor"]

    def packed(self):
        """(ptype (M,) int32, pobj (M,) int32, pf (M, NPF) float64): primitives for the kernels."""
        if self._packed is None:
            M = len(self._prims)
            ptype = np.array([G.PRIM_TYPES[p.kind] for p in self._prims], dtype=np.int32)
            pobj = np.full(M, -1, dtype=np.int32)
            for o in self.objects:
                pobj[o.prim_start : o.prim_stop] = o.id
            pf = np.stack(self._rows) if M else np.zeros((0, G.NPF))
            self._packed = (ptype, pobj, np.ascontiguousarray(pf))
        return self._packed

    def artifact_mask(self) -> np.ndarray:
        return np.array([o.role == "artifact" for o in self.objects], dtype=np.bool_)

    def summary(self) -> dict:
        return {
            "kind": self.kind, "seed": self.seed, "length_m": round(self.length, 2),
            "half_width_m": round(self.half_width, 3), "n_objects": len(self.objects),
            "n_prims": len(self._prims), "n_lamps": len(self.lamps),
        }


_NO_PRIMS = (np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.int32), np.zeros((0, G.NPF)))


def _segments(pts: np.ndarray) -> np.ndarray:
    K = len(pts) - 1
    seg = np.zeros((K, G.NSEG), dtype=np.float64)
    f = np.zeros((K, 3))
    for k in range(K):
        d = pts[k + 1] - pts[k]
        L = float(np.hypot(*d))
        if L <= 0:
            raise ValueError("centreline points must be distinct")
        f[k, :2] = d / L
        seg[k, G.SEG_A : G.SEG_A + 2] = pts[k]
        seg[k, G.SEG_LEN] = L
        seg[k, G.SEG_INVL] = 1.0 / L
    s = 0.0
    for k in range(K):
        fk = f[k]
        lk = np.array([-fk[1], fk[0], 0.0])
        m0 = fk if k == 0 else (f[k - 1] + fk) / np.linalg.norm(f[k - 1] + fk)
        m1 = fk if k == K - 1 else (fk + f[k + 1]) / np.linalg.norm(fk + f[k + 1])
        seg[k, G.SEG_F : G.SEG_F + 3] = fk
        seg[k, G.SEG_L : G.SEG_L + 3] = lk
        seg[k, G.SEG_S0] = s
        seg[k, G.SEG_M0 : G.SEG_M0 + 3] = m0
        seg[k, G.SEG_M1 : G.SEG_M1 + 3] = m1
        seg[k, G.SEG_TAU0] = -(lk @ m0) / (fk @ m0)
        seg[k, G.SEG_TAU1] = -(lk @ m1) / (fk @ m1)
        s += seg[k, G.SEG_LEN]
    return seg


def _pack_row(p: S.Prim) -> np.ndarray:
    row = np.zeros(G.NPF, dtype=np.float64)
    row[G.PF_C : G.PF_C + 3] = p.center
    row[G.PF_R : G.PF_R + 9] = p.R.reshape(-1)
    row[G.PF_P : G.PF_P + len(p.params)] = p.params
    row[G.PF_COL : G.PF_COL + 3] = p.color
    row[G.PF_SHINE] = p.shine
    row[G.PF_EXP] = p.exponent
    row[G.PF_EMIT] = p.emit
    row[G.PF_TEX] = p.texture
    row[G.PF_BS : G.PF_BS + 3] = p.center
    # bounding sphere about the centre: the local half extents bound every kind
    row[G.PF_BS + 3] = float(np.linalg.norm(p.half_extents())) * 1.0001 + 1e-6
    return row




# =================================================================================================
# building worlds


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


_NO_FOOTPRINT = ("rail", "sleeper", "pipe", "duct", "lamp")


def simple_world(kind: str = "tunnel", points=((0.0, 0.0), (60.0, 0.0)), *, half_width: float = 2.0,
                 wall_height: float = 3.0, arch_rise: float = 0.0, radius: float = 2.5,
                 centre_height: float = 1.2, wall_bgr=(0.3, 0.3, 0.3), floor_bgr=(0.2, 0.2, 0.2)) -> World:
    """A smooth passage with exactly known geometry (no roughness, no noise, no objects): a drift
    ``|y| <= half_width``, ``0 <= z <= wall_height`` (+ an elliptic arch of ``arch_rise``), or a
    cave tube of ``radius`` around height ``centre_height``, along the polyline ``points``."""
    sec = np.zeros(G.NSEC)
    sec[G.SEC_KIND] = 0 if kind == "tunnel" else 1
    if kind == "tunnel":
        sec[G.SEC_A], sec[G.SEC_HW], sec[G.SEC_B] = half_width, wall_height, arch_rise
    elif kind == "cave":
        sec[G.SEC_A], sec[G.SEC_HW] = radius, centre_height
        sec[G.SEC_PICELL] = 10.0
    else:
        raise ValueError(f"unknown world kind {kind!r} (known: {', '.join(KINDS)})")
    sec[G.SEC_ICELL] = 20.0
    sec[G.SEC_WALL : G.SEC_WALL + 3] = wall_bgr
    sec[G.SEC_FLOOR : G.SEC_FLOOR + 3] = floor_bgr
    return World(kind, np.asarray(points, dtype=np.float64), sec)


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


__all__ = ["World", "WorldObject", "Lamp", "make_world", "simple_world", "place_object", "dress", "passage", "KINDS"]
