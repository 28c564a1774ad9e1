# Enhanced HOPE, CPU-trainable size: ±51.2 m, 0.8 m pillars → 128 x 128 BEV, head at 1.6 m cells.
# Every key is documented in ehope/model/config.py; unknown keys are an error.
name: ehope_tiny
pillars:
  point_range: [-51.2, -51.2, -3.0, 51.2, 51.2, 5.0]
  pillar_size: [0.8, 0.8]
  channels: 32
backbone:
  channels: [32, 64, 128]
  strides: [2, 2, 2]
  # blocks[route][stage] for shallow, medium, deep; deeper routes extend the shallow blocks.
  blocks: [[1, 1, 1], [2, 3, 3], [3, 5, 5]]
  neck_channels: 32
  out_stride: 2
head:
  channels: 32
  min_radius: 2
  max_objects: 256
agents:
  num_agents: 128
  dim: 64
  match_radius: 1.5
interaction:
  kind: ghn
routing:
  mode: lid
decode:
  score_threshold: 0.1
  max_detections: 200
