"""The artifact catalogue: the seven RGB-detectable classes of the SubT Final Event.

One place for what every part of the project knows about an artifact class: its name and index,
its physical size (the size score g_size and the renderer), its characteristic colours (the
renderer paints them; the colour filter f2 looks for them) and the colour-score multiplier
beta_l of the paper's f2. The daemon's config may override the filter values per class; these
are the defaults.

Sizes are the artifact's bounding dimensions in metres, sorted largest first (the size score
compares sorted extents, so orientation does not matter). Colours are BGR uint8 for rendering;
the HSV ranges use OpenCV's scale (H in 0..179, S and V in 0..255) and are deliberately wide
(the paper: "M_l must accept a wide spectrum of color"), because underground light is dim,
coloured and uneven.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ArtifactClass:
    index: int
    name: str
    size_m: tuple[float, float, float]  # bounding extents, largest first
    colors_bgr: tuple[tuple[int, int, int], ...]  # main colour first
    hsv_ranges: tuple[tuple[tuple[int, int, int], tuple[int, int, int]], ...]  # (lo, hi) pairs, inclusive
    beta: float  # colour-score multiplier beta_l > 1: g_col = min(beta * p, 1)

    @property
    def size_array(self) -> np.ndarray:
        return np.asarray(self.size_m, dtype=np.float64)


def _c(*bgr):
    return tuple(tuple(c) for c in bgr)


# Reds wrap around H = 0/179 in OpenCV's HSV, so they take two ranges.
_RED = (((0, 70, 40), (12, 255, 255)), ((160, 70, 40), (179, 255, 255)))
_ORANGE = (((3, 80, 40), (28, 255, 255)),)
_BLUE = (((90, 60, 30), (135, 255, 255)),)
_HIVIS = (((5, 90, 50), (40, 255, 255)),)  # orange through yellow-green reflective jackets
_WHITE = (((0, 0, 120), (179, 60, 255)),)
_CYAN = (((78, 50, 50), (105, 255, 255)),)

ARTIFACTS: tuple[ArtifactClass, ...] = (
    ArtifactClass(0, "backpack", (0.45, 0.33, 0.22), _c((20, 60, 230), (30, 30, 30)), _RED + _ORANGE, 4.0),
    ArtifactClass(1, "drill", (0.27, 0.24, 0.09), _c((10, 110, 240), (25, 25, 25)), _ORANGE, 5.0),
    ArtifactClass(2, "fire_extinguisher", (0.56, 0.16, 0.16), _c((25, 25, 200), (40, 40, 40)), _RED, 3.0),
    ArtifactClass(3, "helmet", (0.30, 0.23, 0.16), _c((235, 235, 235), (200, 200, 200)), _WHITE, 3.0),
    ArtifactClass(4, "cube", (0.30, 0.30, 0.30), _c((230, 200, 60), (245, 235, 180)), _CYAN + _BLUE, 3.0),
    ArtifactClass(5, "rope", (0.50, 0.50, 0.12), _c((200, 90, 20), (150, 60, 10)), _BLUE, 4.0),
    ArtifactClass(6, "survivor", (1.10, 0.60, 0.50), _c((20, 140, 250), (60, 60, 60), (140, 160, 190)), _HIVIS, 6.0),
)

NAMES: tuple[str, ...] = tuple(a.name for a in ARTIFACTS)
BY_NAME: dict[str, ArtifactClass] = {a.name: a for a in ARTIFACTS}


def artifact(name_or_index: str | int) -> ArtifactClass:
    """Look a class up by name or index; a KeyError names the known classes."""
    if isinstance(name_or_index, (int, np.integer)):
        if 0 <= int(name_or_index) < len(ARTIFACTS):
            return ARTIFACTS[int(name_or_index)]
    elif name_or_index in BY_NAME:
        return BY_NAME[name_or_index]
    raise KeyError(f"unknown artifact class {name_or_index!r}; known: {', '.join(NAMES)}")
