# pilot adapters-late-identity-1000-vs-240-steps: the study's adapters_late_identity run config (seed 0; seeds 1 and 2 differ only in `seed`) trained 1000 steps instead of 240 (optim.schedule_steps and run.max_steps), everything else as the study's row
name: adapters_late_identity
description: adapters at the late stage (1D features only), each starting as the identity
target: bev
adapters: late
raw_bev_feature: true
freeze_teacher: true
feature_alignment: true
mask: true
action_loss: true
seg_loss: true
batch_size: 8
epochs: 60
seed: 0
previous_action_input: true
sampler: chunk
student_gradient: seg
student_checkpoint: null
freeze_student: false
teacher_checkpoint: null
optim:
  lr: 0.001
  weight_decay: 1.0e-07
  schedule: cosine
  warmup_steps: 20
  final_lr_fraction: 0.0
  grad_clip: 35.0
  schedule_steps: 1000
  ema_decay: 0.98
loss:
  tap_weights:
    cnn0: 50.0
    cnn1: 20.0
    cnn2: 10.0
    cnn3: 5.0
    cnn4: 2.0
    cnn5: 1.0
    latent: 2.5
    policy_head: 0.0
  action_weight: 2.0
  override_accel_beta:
  - 0.8
  - 5.5
  seg_weight: 1.0
  seg_bce_weight: 1.0
  seg_dice_weight: 1.0
  seg_dice_classes: present
student:
  bev_res_m: 0.8
  margin_m: 0.0
  use_lidar: true
  use_cameras: true
  history: true
  lidar_channels: 32
  camera_channels: 32
  image_stride: 4
  camera_lift: ipm
  ipm_heights_m:
  - 0.0
  - 1.0
  lss_depth_bins: 24
  lss_depth_m:
  - 2.0
  - 40.0
  raw_channels: 16
adapter:
  raw_stack_channels:
  - 16
  - 16
  - 32
  - 32
  - 64
  - 64
  raw_proj_dim: 256
  head_hidden: 256
  init: identity
run:
  val_fraction: 0.1
  eval_every: null
  checkpoint_every: null
  trimmed: true
  workers: 1
  max_steps: 1000
  nonfinite: stop
  world_size: 1
  device: cpu
