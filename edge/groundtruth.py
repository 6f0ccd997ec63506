"""How a simulated run did against its ground truth: a :class:`~edge.pipeline.StageObserver`.

With a source that knows the world (``edge.sources.base.GroundTruth``: the artifacts, which camera
saw which, the labelled boxes of every delivered frame), :class:`GroundTruthScore` matches each
f1 detection to a labelled box (same class, IoU >= 0.3), counts the false positives left after
f1, f2 and f3, and at the end matches every reported object to the nearest artifact of its class
(within 2 m): which artifacts were reported, once or more, the localization error, the false
reports. On a robot there is no ground truth and no observer: the pipeline runs without it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["GroundTruthScore", "iou"]

MATCH_IOU = 0.3
MATCH_RADIUS_M = 2.0


def iou(a, b) -> float:
    x1, y1 = max(a[0], b[0]), max(a[1], b[1])
    x2, y2 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, x2 - x1) * max(0.0, y2 - y1)
    ua = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / ua if ua > 0 else 0.0


class GroundTruthScore:
    """The observer of one run (module doc). Tags are artifact ids (None: a false positive)."""

    def __init__(self, gt):
        self.gt = gt
        self.inferred_ids: set[int] = set()
        self.detected_ids: set[int] = set()
        self.fp = {"f1": 0, "f2": 0, "f3": 0}

    def _labels(self, camera: str, frame) -> list[dict]:
        return self.gt.labels(camera, frame.meta) if self.gt.labels is not None else []

    # -- StageObserver -------------------------------------------------------------------------
    def inferred(self, camera: str, frame) -> None:
        for lab in self._labels(camera, frame):
            self.inferred_ids.add(lab["artifact_id"])

    def f1(self, camera: str, frame, boxes, classes) -> list:
        labels = self._labels(camera, frame)
        tags = []
        for box, cls in zip(boxes, classes):
            best, best_iou = None, MATCH_IOU
            for lab in labels:
                if lab["cls"] != int(cls):
                    continue
                v = iou(box, lab["box"])
                if v >= best_iou:
                    best, best_iou = lab["artifact_id"], v
            tags.append(best)
        self.fp["f1"] += sum(1 for t in tags if t is None)
        self.detected_ids.update(t for t in tags if t is not None)
        return tags

    def f2(self, tags: list) -> None:
        self.fp["f2"] += sum(1 for t in tags if t is None)

    def f3(self, tag) -> None:
        if tag is None:
            self.fp["f3"] += 1

    # -- the end of the run --------------------------------------------------------------------
    def summary(self, latest_reports: dict) -> dict:
        """``latest_reports``: object id -> its latest report (``position``, ``label``)."""
        gt = self.gt
        arts = {a["id"]: a for a in gt.artifacts}
        per_art: dict[int, list] = {}
        false_reports = []
        errors = []
        for oid, rep in latest_reports.items():
            pos = np.asarray(rep.position, float)
            best, bd = None, MATCH_RADIUS_M
            for a in gt.artifacts:
                if a["cls"] != rep.label:
                    continue
                d = float(np.linalg.norm(pos - np.asarray(a["position"])))
                if d <= bd:
                    best, bd = a["id"], d
            if best is None:
                false_reports.append(oid)
            else:
                per_art.setdefault(best, []).append((oid, bd))
        rows = []
        for aid, reps in sorted(per_art.items()):
            reps.sort(key=lambda x: x[1])
            errors.append(reps[0][1])
            rows.append({"artifact": aid, "class": arts[aid]["name"], "reports": len(reps),
                         "error_m": round(reps[0][1], 3), "objects": [r[0] for r in reps]})
        seen = gt.seen_any
        f4_fp = len(false_reports) + sum(len(r) - 1 for r in per_art.values())
        return {
            "artifacts": len(arts),
            "seen_by_a_camera": sorted(seen),
            "in_inferred_frames": sorted(self.inferred_ids),
            "detected": sorted(self.detected_ids),
            "reported": sorted(per_art),
            "exactly_one_report": sorted(a for a, r in per_art.items() if len(r) == 1),
            "duplicates": {str(a): len(r) for a, r in per_art.items() if len(r) > 1},
            "missed_seen": sorted(set(seen) - set(per_art)),
            "false_reports": false_reports,
            "match_radius_m": MATCH_RADIUS_M,
            "median_error_m": round(float(np.median(errors)), 3) if errors else None,
            "p90_error_m": round(float(np.percentile(errors, 90)), 3) if errors else None,
            "per_artifact": rows,
            "false_positives_by_stage": {**self.fp, "f4": f4_fp},
        }
