# Pilot (results/study-pilots/teacher-seed1): configs/experiments/study.yaml with the teacher trained from seed 1,
# one student row (adapters_late_identity, one training), no student DAgger, no rule rows but the teacher's.
# Written from study.yaml (a `base:` cannot remove its student_dagger section).
#   drivekit study --experiment results/study-pilots/configs/study_teacher_seed1.yaml --out OUT \
#     --results results/study-pilots/teacher-seed1 --quiet
name: study-teacher-seed1
benchmark: default
workers: 2
bev_layout: roach15-144
teacher:
  expert_episodes: 144
  dagger_rounds: 6
  dagger_episodes: 54
  epochs: 10
  dagger_epochs: 4
  store_every: 3
  max_episode_steps: 450
  choose:
    episodes: 9
    split: val
  seed: 1
distill_data:
  episodes: 36
  max_steps: 450
  store_every: 3
  formats:
  - zarr
  cameras:
    width: 64
    height: 48
  lidar_max_points: 2048
train:
  max_steps: 240
  batch_size: 8
  threads: 1
  parallel: 2
  loader_workers: 1
  optim:
    lr: 0.001
    warmup_steps: 20
    ema_decay: 0.98
  student:
    use_cameras: true
    bev_res_m: 0.8
    raw_channels: 16
  loss:
    seg_dice_classes: present
  adapter:
    raw_stack_channels:
    - 16
    - 16
    - 32
    - 32
    - 64
    - 64
    raw_proj_dim: 256
  recipe:
    student_gradient: seg
  seeds: 1
agents:
- adapters_late_identity
eval:
  split: eval
  episodes: 45
  max_steps: 450
  reference_agents:
  - expert
  - teacher
  - teacher+rule
  agents_with_rule: []
  pairs:
  - - adapters_late_identity
    - teacher
preview:
  scenario: intersection-left
  seed: 3
  max_steps: 250
  every: 2
description: 'Pilot: the study from nothing with its teacher trained from another seed (every row''s teacher in
  the study of record is one training, seed 0) and one student row, the best of the study of record (adapters at
  the late stage, started as the identity), one training; also the idle wall time of a study''s teacher stage, measured'
