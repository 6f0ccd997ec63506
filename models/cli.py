"""``edge-models``: synthetic data, training, evaluation and model info."""

from earlap.cli import dispatch

COMMANDS = {
    "synth": ("models.synth", "render a synthetic SubT artifact dataset in YOLO format"),
    "train": ("models.train", "train or fine-tune a YOLOv5-family model"),
    "eval": ("models.evaluate", "COCO mAP, per-class P/R and F1-optimal thresholds"),
    "errors": ("models.errors", "where the mAP50 goes: error kinds, their ceilings, sizes, distractors"),
    "info": ("models.info", "parameters, MACs and a per-layer table"),
    "demo": ("models.demo", "synthesize a small set and evaluate the committed demo model on it"),
}


def main(argv=None) -> int:
    return dispatch("edge-models", "The YOLOv5 family: data, training, evaluation.", COMMANDS, argv)
