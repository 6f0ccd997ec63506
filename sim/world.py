"""The synthetic SubT world's data model: one passage, the objects in it and the geometric queries
on them. :class:`World` holds a passage (a polyline centreline extruded with one cross-section;
world frame z up, the floor at z = 0, the start at the origin heading +x), its objects with their
ground truth (:class:`WorldObject`: class, world pose, centre and extents), their primitives packed
for the numba kernels of :mod:`sim.kernels` (which cast rays against :attr:`World.seg`,
:attr:`World.sec` and :meth:`World.packed`) and its lamps (:class:`Lamp`); it answers geometric
queries (``frame_at``, ``locate``, ``cast``, wall offsets) and adds, copies and removes objects.
:func:`simple_world` builds one with exactly known smooth geometry (tests). Nothing here draws
random numbers: the random generator (``make_world``) is :mod:`sim.worldgen`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from sim import kernels as G
from sim import shapes as S
from sim.noise import profile_table, surface_table

KINDS = ("tunnel", "cave")
ROLES = ("artifact", "distractor", "clutter")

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


__all__ = ["World", "WorldObject", "Lamp", "simple_world", "KINDS"]
