"""The synthetic source's drive: the world it runs through and the timed base poses along the route.

:func:`sim.make_route` drives ``route.length_m`` along the passage's centreline; :class:`OutAndBack`
drives it out, turns in place (``turn_deg_s``, smoothstep in angle), and drives back, so a 30 m
route fills ``duration_s`` = 60 s and the return pass re-observes every artifact from the other side
with other cameras (a real test of the reconciler). :func:`route_objects` makes the world, the
drive and its speed from a :class:`~edge.sources.synthetic.SyntheticConfig`; the render-ahead
cache (:mod:`sim.rendercache`) and the replay (:mod:`sim.source`) both use it.
"""

from __future__ import annotations

import math

import numpy as np

from earlap.errors import UserError
from edge.sources.synthetic import SyntheticConfig


def _smoothstep(x):
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


class OutAndBack:
    """Timed base poses: ``route`` out, a turn in place, ``route`` back (see the module doc)."""

    def __init__(self, route, turn_s: float, out_and_back: bool = True):
        self.route = route
        self.out_s = float(route.duration)
        self.turn_s = float(turn_s) if out_and_back else 0.0
        self.out_and_back = out_and_back
        self.cycle_s = self.out_s + (self.turn_s + self.out_s if out_and_back else 0.0)

    def pose(self, t: float) -> np.ndarray:
        """T_world_base at time t within one cycle (clamped)."""
        r = self.route
        t = min(max(float(t), 0.0), self.cycle_s)
        if t <= self.out_s or not self.out_and_back:
            return r.pose(r.t0 + min(t, self.out_s))
        if t <= self.out_s + self.turn_s:
            T = r.pose(r.t0 + self.out_s)
            yaw = math.pi * _smoothstep((t - self.out_s) / self.turn_s)
        else:
            T = r.pose(r.t0 + self.out_s - (t - self.out_s - self.turn_s))
            yaw = math.pi
        c, s = math.cos(yaw), math.sin(yaw)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        T = T.copy()
        T[:3, :3] = T[:3, :3] @ Rz
        return T

    def poses(self, times) -> np.ndarray:
        """(N,4,4) T_world_base at many times within one cycle (vectorized :meth:`pose`)."""
        r = self.route
        t = np.clip(np.asarray(times, dtype=np.float64), 0.0, self.cycle_s)
        out_leg = t <= self.out_s if self.out_and_back else np.ones(t.shape, bool)
        turn = (~out_leg) & (t <= self.out_s + self.turn_s)
        back = ~(out_leg | turn)
        route_t = np.where(out_leg, np.minimum(t, self.out_s), np.where(turn, self.out_s, self.out_s - (t - self.out_s - self.turn_s)))
        T = r.poses(r.t0 + route_t)
        u = np.clip((t - self.out_s) / max(self.turn_s, 1e-9), 0.0, 1.0)
        yaw = np.where(turn, np.pi * u * u * (3.0 - 2.0 * u), np.where(back, np.pi, 0.0))
        c, s = np.cos(yaw), np.sin(yaw)
        Rz = np.zeros((len(t), 3, 3))
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        T[:, :3, :3] = T[:, :3, :3] @ Rz
        return T

    def velocity(self, t: float, dt: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
        """(linear velocity of the base origin, angular velocity), world frame."""
        a, b = self.pose(t - dt), self.pose(t + dt)
        v = (b[:3, 3] - a[:3, 3]) / (2 * dt)
        dR = b[:3, :3] @ a[:3, :3].T
        angle = math.acos(max(-1.0, min(1.0, (np.trace(dR) - 1) / 2)))
        if angle < 1e-9:
            return v, np.zeros(3)
        axis = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / (2 * math.sin(angle))
        return v, axis * angle / (2 * dt)


def route_objects(cfg: SyntheticConfig):
    from sim.route import make_route
    from sim.worldgen import make_world

    rc = cfg.route
    length = cfg.world.length_m or max(20.0, rc.start_m + rc.length_m + 8.0)
    if rc.start_m + rc.length_m > length - 0.5:
        raise UserError(
            f"synthetic source: route start_m + length_m = {rc.start_m + rc.length_m:g} m does not fit the "
            f"{length:g} m passage (world.length_m); make the world longer or the route shorter"
        )
    world = make_world(cfg.seed, cfg.world.kind, length_m=length, n_artifacts=cfg.world.n_artifacts,
                       n_distractors=cfg.world.n_distractors, clutter=cfg.world.clutter)
    turn_s = 180.0 / rc.turn_deg_s if rc.out_and_back else 0.0
    drive_s = rc.duration_s - turn_s
    if drive_s <= 0:
        raise UserError(f"synthetic source: route.duration_s {rc.duration_s:g} s leaves no time to drive "
                        f"after a {turn_s:g} s turn; raise duration_s or turn_deg_s")
    speed = (2.0 if rc.out_and_back else 1.0) * rc.length_m / drive_s
    route = make_route(world, speed, start_m=rc.start_m, end_m=rc.start_m + rc.length_m)
    return world, OutAndBack(route, turn_s, rc.out_and_back), speed
