"""``edge-export``: prune, swap activations, fine-tune, quantize, export and verify a bundle."""

from earlap.cli import dispatch

COMMANDS = {
    "build": ("export.build", "build a deployment bundle from a checkpoint"),
    "lint": ("export.lint", "check an ONNX graph against TensorRT's rules"),
    "verify": ("export.verify", "re-check a bundle's hashes and schema and run each graph"),
    "engine": ("export.engine", "build a TensorRT engine from a bundle (needs the tensorrt package)"),
    "device-check": ("export.devicecheck", "on the Jetson: engine, comparison with onnxruntime, mAP50, timing and rate plan, one report"),
    "sensitivity": ("export.sensitivity", "per-layer INT8 sensitivity: each Conv left in float, ranked; the fewest to keep float"),
    "speed": ("export.speed", "side-by-side CPU latency of the export's graph variants (random weights)"),
}


def main(argv=None) -> int:
    return dispatch("edge-export", "Deployment export for TensorRT and onnxruntime.", COMMANDS, argv)
