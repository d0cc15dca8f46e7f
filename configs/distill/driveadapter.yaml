# DriveAdapter (ICCV 2023), the full recipe: student BEV -> frozen teacher with an adapter after every tap,
# masked feature alignment + action loss through the frozen teacher. Numbers from docs/reference.md
# (#driveadapter-losses, #driveadapter-training).
name: driveadapter
description: "DriveAdapter: adapters at every tap, raw BEV feature, frozen teacher, masked alignment + action loss"
target: bev
adapters: all
raw_bev_feature: true
freeze_teacher: true
feature_alignment: true
mask: true
action_loss: true
seg_loss: true
batch_size: 96   # the paper's effective batch
epochs: 60
seed: 0
sampler: chunk   # training batches from a few chunk blocks (cheap reads); `uniform`: torch RandomSampler's draw
optim:
  lr: 1.0e-4
  weight_decay: 1.0e-7
  schedule: cosine
  warmup_steps: 0
  grad_clip: 35.0
  schedule_steps: 0   # 0: the cosine spans epochs x steps per epoch; N: it (and the run) spans N steps
# loss: the paper's constants (tap weights 50 20 10 5 2 1 and latent 2.5, action weight 2.0, the override
# frames' accel Beta (0.8, 5.5), seg weights 1) are stated once, as LossConfig's defaults in distill/config.py
student:
  bev_res_m: 0.4        # 96 x 96 cells over the teacher's 38.4 m window, upsampled x2 to 192 px
  margin_m: 0.0
  use_lidar: true
  use_cameras: true
  history: true         # frames [-1, 0]
  lidar_channels: 32
  camera_channels: 32
  image_stride: 4
  camera_lift: ipm      # chosen by measurement on CPU (bench/bench_models.py)
  ipm_heights_m: [0.0, 1.0]
  lss_depth_bins: 24
  lss_depth_m: [2.0, 40.0]
  raw_channels: 64
adapter:
  raw_stack_channels: [32, 32, 64, 64, 128, 128]
  raw_proj_dim: 1024
  head_hidden: 256
