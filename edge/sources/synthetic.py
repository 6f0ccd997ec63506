"""The synthetic source's configuration: ``sources: [{kind: synthetic, ...}]`` in daemon.yaml.

Only the schema lives in the robot runtime (a config that names the synthetic source must parse
everywhere, and say what is missing where the simulator is not installed); the source itself is
``sim.source`` (the ``sim`` package, docs/sim.md), loaded by ``edge.sources.make_loader`` only
when a config asks for it.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["BlurConfig", "FaultConfig", "OdometryNoise", "RouteConfig", "SyntheticConfig", "WorldConfig"]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class WorldConfig(_Model):
    kind: Literal["tunnel", "cave"] = "tunnel"
    length_m: float | None = Field(None, ge=20, description="passage length; null: route start + length + 8 m")
    n_artifacts: int = Field(7, ge=0, le=100)
    n_distractors: int = Field(6, ge=0, le=100)
    clutter: float = Field(1.0, ge=0)


class RouteConfig(_Model):
    length_m: float = Field(30.0, gt=0, description="one way, along the centreline")
    duration_s: float = Field(60.0, gt=0, description="out, turn and back")
    start_m: float = Field(2.0, ge=0, description="arc length where the route starts")
    turn_deg_s: float = Field(60.0, gt=0, description="turning rate of the turn in place at the far end")
    out_and_back: bool = Field(True, description="false: one way only (then duration_s is the drive)")
    loop: bool = Field(True, description="start over at the end (the stream never ends)")


class BlurConfig(_Model):
    exposure_s: float = Field(0.016, gt=0, le=0.2, description="exposure time: the motion blur of the renders")
    sway_px: float = Field(7.0, ge=0, description="the twins' extra smear (body sway), pixels at 1280 px width")
    min_px: float = Field(3.0, ge=2, description="shortest smear of a twin, in the camera's own pixels")


class OdometryNoise(_Model):
    sigma_xy_per_m: float = Field(0.0, ge=0, description="odometry drift, m per m travelled (0: the true pose)")
    sigma_yaw_per_m: float = Field(0.0, ge=0, description="heading drift, rad per m travelled")


class FaultConfig(_Model):
    target: str = Field(description="a camera name, 'lidar' or 'odometry'")
    kind: Literal["stall", "death", "corrupt", "raise", "block", "dropout", "nan_points"]
    start_s: float = Field(0.0, ge=0)
    end_s: float | None = Field(None, description="null: until the end")
    fraction: float = Field(1.0, ge=0, le=1, description="corrupt / nan_points: the share affected")

    @model_validator(mode="after")
    def _check(self):
        if self.end_s is not None and self.end_s <= self.start_s:
            raise ValueError(f"end_s {self.end_s} must be after start_s {self.start_s}")
        if self.kind in ("dropout", "nan_points") and self.target != "lidar":
            raise ValueError(f"fault {self.kind} applies to target 'lidar', not {self.target!r}")
        return self

    def active(self, t: float) -> bool:
        return t >= self.start_s and (self.end_s is None or t < self.end_s)


class SyntheticConfig(_Model):
    """``sources: [{kind: synthetic, ...}]`` in daemon.yaml."""

    kind: Literal["synthetic"] = "synthetic"
    seed: int = 0
    world: WorldConfig = Field(default_factory=WorldConfig)
    route: RouteConfig = Field(default_factory=RouteConfig)
    camera_hz: float = Field(25.0, gt=0, le=120)
    lidar_hz: float = Field(10.0, gt=0, le=50)
    odometry_hz: float = Field(50.0, gt=0, le=1000)
    key_every: int = Field(7, ge=1, le=50, description="frames per rendered keyframe")
    format: Literal["nv12", "bgr"] = Field("nv12", description="what the cameras deliver")
    cameras: list[str] | None = Field(None, description="rig cameras to simulate; null: all")
    lidar: bool = True
    odometry_noise: OdometryNoise = Field(default_factory=OdometryNoise)
    blur: BlurConfig = Field(default_factory=BlurConfig)
    cache_dir: str | None = Field(None, description="null: $EARLAP_CACHE/synthetic or ~/.cache/earlap/synthetic")
    workers: int | None = Field(None, ge=1, description="render processes; null: all cores")
    speed: float = Field(1.0, gt=0, le=100, description="replay speed (1: real time)")
    faults: list[FaultConfig] = Field(default_factory=list)
