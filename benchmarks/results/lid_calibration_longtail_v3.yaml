lid:
  feature_space: pillar_rp
  estimator: fit
  discard_fraction: 0.1
  voxel_size: 0.2
  point_budget: 6144
  embedding_budget: 1024
  time_speed: 10.0
  newest_sweep_only: true
  density_norm: none
  range_bands:
  - 10.0
  - 20.0
  - 30.0
  - 50.0
  max_range: null
  pillar_size: 0.5
  pillar_range: 51.2
  rp_dim: 32
  rp_seed: 0
  intensity_scale: 0.00392156862745098
  seed: 0
  device: cpu
router:
  centers:
  - 4.731544496883218
  - 4.947456664434834
  - 5.204225134405362
  beta: 4.6315129496392915
  beta_start: 4.6315129496392915
  beta_end: 92.63025899278583
  anneal: exp
thresholds:
  tau1: 4.839500580659026
  tau2: 5.075840899420098
calibration:
  target_shares:
  - 0.4
  - 0.35
  - 0.25
  achieved_shares:
  - 0.4
  - 0.34951456310679613
  - 0.2504854368932039
  n_frames: 1030
  n_invalid: 0
  dataroot: /work/lt_w3
  version: v1.0-ehope
  split: longtail
  sweeps: 1
