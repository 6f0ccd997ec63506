# Hyperparameters for continuing the demo model's training from models/weights/demo-yolov5n.pt
# (edge-models train --weights ... --hyp): demo-hyp.yaml's (nominal batch 16), plus a shorter
# warm-up with every parameter group from zero (one epoch) instead of the from-scratch default
# (3 epochs, biases from 0.1), which is what the export's 2-epoch fine-tunes ran inside until
# 2026-12-25 (docs/export.md). Not shown better for a long continuation: on 2026-12-25, at
# --lr0 0.002 cosine over 40 epochs, the run with this file stood at val mAP50 0.5352 after 2 epochs
# and the run with demo-hyp.yaml at 0.5951 (first 200 val frames; the start: 0.6125;
# bench/results/amd-epyc-2c-24g-03f5c8/curves/): reaching the full rate sooner costs more early.
# Which ends higher is not measured yet.
nbs: 16
warmup_epochs: 1.0
warmup_bias_lr: 0.0
