# Pilot (results/study-pilots/teacher-seed1-students): the teacher-seed1 pilot's OUT resumed (its teacher, seed 1,
# round 4 chosen on val, and its distillation data), with five student rows of the study, three trainings each,
# and DriveAdapter with the rule. The teacher and data sections are the teacher-seed1 pilot's, unchanged, so the
# study reuses them; its adapters_late_identity run becomes this row's seed 0.
#   drivekit study --experiment results/study-pilots/configs/study_teacher_seed1_students.yaml --out OUT \
#     --results results/study-pilots/teacher-seed1-students --quiet
name: study-teacher-seed1-students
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
  seeds: 3
agents:
- adapters_late_identity
- driveadapter
- student_frozen_teacher
- wo_mask
- wo_feature_alignment
eval:
  split: eval
  episodes: 45
  max_steps: 450
  reference_agents:
  - expert
  - teacher
  - teacher+rule
  agents_with_rule:
  - driveadapter
  pairs:
  - - student_frozen_teacher
    - teacher
  - - adapters_late_identity
    - student_frozen_teacher
  - - adapters_late_identity
    - teacher
  - - driveadapter+rule
    - teacher+rule
preview:
  scenario: intersection-left
  seed: 3
  max_steps: 250
  every: 2
description: 'Pilot: five student rows of the study (DriveAdapter, the student + frozen teacher, the identity-initialised
  late adapters, w/o mask, w/o feature alignment), three trainings each, on the teacher trained from seed 1 (its
  best round on val drove 94.5 DS against 85.6 for the study teacher''s, seed 0)'
