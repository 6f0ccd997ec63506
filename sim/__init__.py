"""The synthetic SubT world: tunnels and caves with artifacts, rendered through calib camera models.

```python
from sim import make_world, render, simulate_scan, RenderSettings, make_route
world = make_world(seed=0, kind="tunnel")       # geometry + artifacts (ground truth) + distractors
out = render(world, cam.model, T_world_camera, RenderSettings(), rng)
out.image, out.labels                           # (H,W,3) uint8 BGR; [Label(cls, name, box_xyxy, ...)]
pts = simulate_scan(world, T_world_lidar, rig.lidar, rng)   # (N,3) float32 in the LiDAR frame
route = make_route(world, speed_mps=1.0); route.pose(t)     # T_world_base along the centreline
```
torch-free (edge/ never imports torch). See docs/sim.md.
"""

from sim.lidar import lidar_rays, simulate_scan
from sim.render import Headlight, Label, RenderOutput, Renderer, RenderSettings, blur_from_motion, render
from sim.route import Route, make_route
from sim.world import KINDS, World, WorldObject, simple_world
from sim.worldgen import make_world, place_object

__all__ = [
    "make_world",
    "World",
    "WorldObject",
    "place_object",
    "simple_world",
    "KINDS",
    "render",
    "Renderer",
    "RenderSettings",
    "RenderOutput",
    "Headlight",
    "Label",
    "blur_from_motion",
    "simulate_scan",
    "lidar_rays",
    "make_route",
    "Route",
]
