# YOLOv5 v6+/v7.0, P5 family: three detection levels at strides 8, 16 and 32.
# The project's own config format (docs/models.md, "Config format"):
#   variants: name -> depth and width multiples applied to the layer table
#   anchors:  (w, h) pairs in input pixels, one row per detection level, smallest stride first
#   layers:   [from, repeats, module, {args}], with channel counts and repeats before scaling;
#             from is -1 (the previous layer), a layer index, or a list of them (Concat, Detect)
format: earlap.yolov5/1
family: p5
variants:
  yolov5n: {depth: 0.33, width: 0.25}
  yolov5s: {depth: 0.33, width: 0.50}
  yolov5m: {depth: 0.67, width: 0.75}
  yolov5l: {depth: 1.00, width: 1.00}
  yolov5x: {depth: 1.33, width: 1.25}
anchors:
  - [[10, 13], [16, 30], [33, 23]]       # P3/8
  - [[30, 61], [62, 45], [59, 119]]      # P4/16
  - [[116, 90], [156, 198], [373, 326]]  # P5/32
layers:
  # backbone
  - [-1, 1, Conv, {out: 64, k: 6, s: 2, p: 2}]   # 0  P1/2
  - [-1, 1, Conv, {out: 128, k: 3, s: 2}]        # 1  P2/4
  - [-1, 3, C3, {out: 128}]                      # 2
  - [-1, 1, Conv, {out: 256, k: 3, s: 2}]        # 3  P3/8
  - [-1, 6, C3, {out: 256}]                      # 4
  - [-1, 1, Conv, {out: 512, k: 3, s: 2}]        # 5  P4/16
  - [-1, 9, C3, {out: 512}]                      # 6
  - [-1, 1, Conv, {out: 1024, k: 3, s: 2}]       # 7  P5/32
  - [-1, 3, C3, {out: 1024}]                     # 8
  - [-1, 1, SPPF, {out: 1024, k: 5}]             # 9
  # head
  - [-1, 1, Conv, {out: 512, k: 1, s: 1}]        # 10
  - [-1, 1, Upsample, {scale: 2}]                # 11
  - [[-1, 6], 1, Concat, {dim: 1}]               # 12 cat backbone P4
  - [-1, 3, C3, {out: 512, shortcut: false}]     # 13
  - [-1, 1, Conv, {out: 256, k: 1, s: 1}]        # 14
  - [-1, 1, Upsample, {scale: 2}]                # 15
  - [[-1, 4], 1, Concat, {dim: 1}]               # 16 cat backbone P3
  - [-1, 3, C3, {out: 256, shortcut: false}]     # 17 P3/8 out
  - [-1, 1, Conv, {out: 256, k: 3, s: 2}]        # 18
  - [[-1, 14], 1, Concat, {dim: 1}]              # 19 cat head P4
  - [-1, 3, C3, {out: 512, shortcut: false}]     # 20 P4/16 out
  - [-1, 1, Conv, {out: 512, k: 3, s: 2}]        # 21
  - [[-1, 10], 1, Concat, {dim: 1}]              # 22 cat head P5
  - [-1, 3, C3, {out: 1024, shortcut: false}]    # 23 P5/32 out
  - [[17, 20, 23], 1, Detect, {}]                # 24 Detect(P3, P4, P5)
