# YOLOv5 v6+/v7.0, P6 family: four detection levels at strides 8, 16, 32 and 64.
# The project's own config format (docs/models.md, "Config format"); see yolov5-p5.yaml.
format: earlap.yolov5/1
family: p6
variants:
  yolov5n6: {depth: 0.33, width: 0.25}
  yolov5s6: {depth: 0.33, width: 0.50}
  yolov5m6: {depth: 0.67, width: 0.75}
  yolov5l6: {depth: 1.00, width: 1.00}
  yolov5x6: {depth: 1.33, width: 1.25}
anchors:
  - [[19, 27], [44, 40], [38, 94]]        # P3/8
  - [[96, 68], [86, 152], [180, 137]]     # P4/16
  - [[140, 301], [303, 264], [238, 542]]  # P5/32
  - [[436, 615], [739, 380], [925, 792]]  # P6/64
layers:
  # backbone
  - [-1, 1, Conv, {out: 64, k: 6, s: 2, p: 2}]   # 0  P1/2
  - [-1, 1, Conv, {out: 128, k: 3, s: 2}]        # 1  P2/4
  - [-1, 3, C3, {out: 128}]                      # 2
  - [-1, 1, Conv, {out: 256, k: 3, s: 2}]        # 3  P3/8
  - [-1, 6, C3, {out: 256}]                      # 4
  - [-1, 1, Conv, {out: 512, k: 3, s: 2}]        # 5  P4/16
  - [-1, 9, C3, {out: 512}]                      # 6
  - [-1, 1, Conv, {out: 768, k: 3, s: 2}]        # 7  P5/32
  - [-1, 3, C3, {out: 768}]                      # 8
  - [-1, 1, Conv, {out: 1024, k: 3, s: 2}]       # 9  P6/64
  - [-1, 3, C3, {out: 1024}]                     # 10
  - [-1, 1, SPPF, {out: 1024, k: 5}]             # 11
  # head
  - [-1, 1, Conv, {out: 768, k: 1, s: 1}]        # 12
  - [-1, 1, Upsample, {scale: 2}]                # 13
  - [[-1, 8], 1, Concat, {dim: 1}]               # 14 cat backbone P5
  - [-1, 3, C3, {out: 768, shortcut: false}]     # 15
  - [-1, 1, Conv, {out: 512, k: 1, s: 1}]        # 16
  - [-1, 1, Upsample, {scale: 2}]                # 17
  - [[-1, 6], 1, Concat, {dim: 1}]               # 18 cat backbone P4
  - [-1, 3, C3, {out: 512, shortcut: false}]     # 19
  - [-1, 1, Conv, {out: 256, k: 1, s: 1}]        # 20
  - [-1, 1, Upsample, {scale: 2}]                # 21
  - [[-1, 4], 1, Concat, {dim: 1}]               # 22 cat backbone P3
  - [-1, 3, C3, {out: 256, shortcut: false}]     # 23 P3/8 out
  - [-1, 1, Conv, {out: 256, k: 3, s: 2}]        # 24
  - [[-1, 20], 1, Concat, {dim: 1}]              # 25 cat head P4
  - [-1, 3, C3, {out: 512, shortcut: false}]     # 26 P4/16 out
  - [-1, 1, Conv, {out: 512, k: 3, s: 2}]        # 27
  - [[-1, 16], 1, Concat, {dim: 1}]              # 28 cat head P5
  - [-1, 3, C3, {out: 768, shortcut: false}]     # 29 P5/32 out
  - [-1, 1, Conv, {out: 768, k: 3, s: 2}]        # 30
  - [[-1, 12], 1, Concat, {dim: 1}]              # 31 cat head P6
  - [-1, 3, C3, {out: 1024, shortcut: false}]    # 32 P6/64 out
  - [[23, 26, 29, 32], 1, Detect, {}]            # 33 Detect(P3, P4, P5, P6)
