# Stage 2 of the v2 weights (docs/weights.md): from stage 1's weights, clips of 6 frames 1 s
# apart (5 s of history, the length of an occlusion event) train the Titans memory (paper §3.4)
# with the box head's losses taken on its output, and its recall (16 slots per frame that report
# objects the head no longer sees; they learn the hidden boxes too, docs/memory.md "Recall");
# hard routing; the v2 augmentations drawn once per clip (no ground-truth pasting in clips:
# a pasted object would ride along with the ego).
#   ehope train --recipe ehope_tiny_v2_memory --dataroot data/train
about: ehope_tiny_v2 stage 2 - clips train the episodic memory
simulate:
  suite: train
  seed: 0
model:
  config: ehope_tiny_v2
  init: runs/ehope_tiny_v2_detector/final.safetensors
  recall: 16
data:
  split: synth_train
  sweeps: 3
augment:
  preset: v2
train:
  out: runs/ehope_tiny_v2_memory
  steps: 3000
  batch_size: 6
  clip_length: 6
  clip_stride: 10
  lr: 1.0e-3
  schedule: cosine
  warmup_frac: 0.03
  router_warmup: 0.0
  threads: 2
  checkpoint_every: 250
  log_every: 25
  seed: 1
