"""``edge-export``: prune, swap activations, fine-tune, quantize, export and verify a bundle."""

from calib._cli import dispatch

COMMANDS = {
    "build": ("export.build", "build a deployment bundle from a checkpoint"),
    "lint": ("export.lint", "check an ONNX graph against TensorRT's rules"),
    "verify": ("export.verify", "re-check a bundle's hashes and schema and run each graph"),
}


def main(argv=None) -> int:
    return dispatch("edge-export", "Deployment export for TensorRT and onnxruntime.", COMMANDS, argv)
