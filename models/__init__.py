"""The YOLOv5 v6+/v7.0 detection family in the project's own code (docs/models.md).

    import models
    m = models.build_model("yolov5n", nc=7, act="silu")
    m = models.load_model("best.pt")                       # upstream .pt or project checkpoint
    m = models.load_model("sd.pt", cfg="yolov5n", nc=7)    # bare upstream-keyed state_dict
    models.save_checkpoint(m, "run/last.pt", provenance={...})
"""

from models.checkpoint import Checkpoint, load_checkpoint, load_model, save_checkpoint
from models.config import known_names
from models.yolo import Detect, DetectionModel, build_model

__all__ = [
    "build_model", "load_model", "load_checkpoint", "save_checkpoint", "known_names",
    "DetectionModel", "Detect", "Checkpoint",
]
