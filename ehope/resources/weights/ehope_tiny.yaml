name: ehope_tiny_v2
detector: ehope
pillars:
  point_range:
  - -51.2
  - -51.2
  - -3.0
  - 51.2
  - 51.2
  - 5.0
  pillar_size:
  - 0.8
  - 0.8
  channels: 32
  intensity_scale: 0.00392156862745098
backbone:
  channels:
  - 32
  - 64
  - 128
  strides:
  - 2
  - 2
  - 2
  blocks:
  - - 1
    - 1
    - 1
  - - 2
    - 3
    - 3
  - - 3
    - 5
    - 5
  neck_channels: 32
  out_stride: 1
  groups: 8
head:
  channels: 32
  num_classes: 10
  min_radius: 2
  gaussian_overlap: 0.1
  max_objects: 256
  velocity: true
agents:
  num_agents: 128
  dim: 64
  min_score: 0.0
  match_radius: 1.5
  hidden: 128
interaction:
  kind: ghn
  options: {}
routing:
  mode: lid
  monitor: {}
  router:
    centers:
    - 4.776
    - 4.958
    - 5.221
    beta: 5.48
    beta_start: 5.48
    beta_end: 109.6
  seed: 0
decode:
  score_threshold: 0.1
  nms_radius:
  - 2.0
  - 3.46
  - 3.16
  - 3.16
  - 3.46
  - 0.42
  - 0.92
  - 0.92
  - 0.42
  - 1.0
  max_detections: 200
  physical_bounds: true
  heading_from_motion: 0.0
loss:
  heatmap: 1.0
  regression: 0.25
  code_weights:
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 1.0
  - 0.2
  - 0.2
  agent_class: 1.0
  agent_box: 0.25
  min_points: 1
memory:
  dim: 64
  heads: 4
  horizon: 50
  tokens_per_frame: 64
  pos_scale: 50.0
  time_scale: 5.0
  ltm_key_dim: 32
  ltm_hidden: 64
  ltm_lr: 1.0
  ltm_momentum: 0.5
  ltm_decay: 0.002
  gate_ws: 5.0
  gate_wr: 10.0
  gate_b: -11.0
  dropout: 0.0
  recall: 16
  recall_radius: 2.0
  recall_min_score: 0.2
  recall_decay: 0.9
  recall_max_age: 8.0
anchors: null
sparse: null
