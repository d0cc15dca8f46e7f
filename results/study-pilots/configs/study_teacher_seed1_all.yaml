# Pilot (results/study-pilots/teacher-seed1-all-rows): configs/experiments/study.yaml with the teacher of seed 1 and
# train.choose_seed. It resumes the OUT of the teacher-seed1 and teacher-seed1-students pilots (their teacher,
# distillation data, 15 trainings and closed-loop rows are reused as they are; the 15 val drives of the
# training-choice-by-val pilot were copied into OUT/choice/NAME/seed-k, the layout choose_training keeps, so they
# are not driven again). Three trainings of every student row, each driven alone on 18 val episodes; each row is
# evaluated with its best training only (45 eval episodes).
#   drivekit study --experiment results/study-pilots/configs/study_teacher_seed1_all.yaml --out OUT \
#     --results results/study-pilots/teacher-seed1-all-rows --quiet
name: study-teacher-seed1-all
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
  per_agent:
    bc_student:
      student_gradient: all
  seeds: 3
  choose_seed:
    episodes: 18
    split: val
agents:
- bc_student
- student_frozen_teacher
- driveadapter
- wo_feature_alignment
- wo_mask
- wo_action_loss
- adapters_early
- adapters_late
- adapters_late_identity
- wo_raw_bev_feature
- unfrozen_teacher
student_dagger:
  agents:
  - driveadapter
  - adapters_late_identity
  episodes: 36
  teacher_prob: 0.3
  rounds: 1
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
  - driveadapter+sdagger1
  - adapters_late_identity
  pairs:
  - - student_frozen_teacher
    - teacher
  - - adapters_late_identity
    - student_frozen_teacher
  - - adapters_late_identity
    - adapters_late
  - - adapters_late_identity+rule
    - teacher+rule
preview:
  scenario: intersection-left
  seed: 3
  max_steps: 250
  every: 2
description: 'Pilot: every row of the study on the teacher trained from seed 1 (the teacher-seed1 pilot''s OUT, resumed),
  three trainings of every student row, each driven on 18 val episodes, and only the best evaluated (train.choose_seed);
  the student-DAgger rows start from the chosen training'
