"""The robot runtime: frame selection, detector runtime, LiDAR range, filters, scheduler, daemon.

Never imports torch, models or export (see DESIGN.md): the robot runs onnxruntime, numpy,
OpenCV, numba and gtsam.
"""
