# Hyperparameters for continuing the demo model's training from models/weights/demo-yolov5n.pt
# (edge-models train --weights ... --hyp): demo-hyp.yaml's (nominal batch 16), plus a warm-up fit
# for a network that is already trained: one epoch, every parameter group from zero. The
# from-scratch default (3 epochs, biases from 0.1) is what the export's 2-epoch fine-tunes ran
# inside until 2026-12-25 (docs/export.md), and a continuation with it stood 1.7 val points below
# its starting model after 2 epochs (not a controlled comparison).
nbs: 16
warmup_epochs: 1.0
warmup_bias_lr: 0.0
