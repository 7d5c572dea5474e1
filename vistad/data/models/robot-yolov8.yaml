# vistad robot detector: the YOLOv8 detection architecture, reduced (one class, "robot").
# yolov8n's layers (depth 0.33) at width 0.25 with every stage from P3 down capped at 64 channels
# (yolov8n: 64/128/256): ~0.9 M parameters, a ~4 MB fp32 ONNX, ~6 ms per 320 px frame on 2 CPU
# threads. The robot is one small, simple shape; a narrow network is enough and twice as fast.
# Channel counts are written out (width_multiple 1.0) so no scale guessing is involved.
# Built from this definition only (no pretrained weights): `vistad detector train` never downloads.
nc: 1
depth_multiple: 0.33
width_multiple: 1.0

backbone:
  # [from, repeats, module, args]
  - [-1, 1, Conv, [16, 3, 2]] # 0-P1/2
  - [-1, 1, Conv, [32, 3, 2]] # 1-P2/4
  - [-1, 3, C2f, [32, True]]
  - [-1, 1, Conv, [64, 3, 2]] # 3-P3/8
  - [-1, 6, C2f, [64, True]]
  - [-1, 1, Conv, [64, 3, 2]] # 5-P4/16
  - [-1, 6, C2f, [64, True]]
  - [-1, 1, Conv, [64, 3, 2]] # 7-P5/32
  - [-1, 3, C2f, [64, True]]
  - [-1, 1, SPPF, [64, 5]] # 9

head:
  - [-1, 1, nn.Upsample, [None, 2, "nearest"]]
  - [[-1, 6], 1, Concat, [1]] # cat backbone P4
  - [-1, 3, C2f, [64]] # 12

  - [-1, 1, nn.Upsample, [None, 2, "nearest"]]
  - [[-1, 4], 1, Concat, [1]] # cat backbone P3
  - [-1, 3, C2f, [64]] # 15 (P3/8-small)

  - [-1, 1, Conv, [64, 3, 2]]
  - [[-1, 12], 1, Concat, [1]] # cat head P4
  - [-1, 3, C2f, [64]] # 18 (P4/16-medium)

  - [-1, 1, Conv, [64, 3, 2]]
  - [[-1, 9], 1, Concat, [1]] # cat head P5
  - [-1, 3, C2f, [64]] # 21 (P5/32-large)

  - [[15, 18, 21], 1, Detect, [nc]] # Detect(P3, P4, P5)
