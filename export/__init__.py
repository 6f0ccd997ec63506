"""Deployment export: channel pruning, SiLU->ReLU, recovery fine-tune, ONNX, INT8 for CPU and
TensorRT, the TensorRT lint and build recipe, and the bundle (docs/export.md).

Modules: prune, activation, onnx_export, calibration, quantize, lint (+ trt_ops), tensorrt, bundle,
report; commands build, lint, verify, engine, speed.
"""
