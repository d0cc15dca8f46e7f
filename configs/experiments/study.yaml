# The paper's Tables 1, 4 and 5 on our benchmark, sized to finish in about 35 minutes on an idle 2-core CPU.
# `drivekit study --scale K` multiplies episode counts and training steps for bigger machines.
name: study
benchmark: default
workers: 2
teacher:                      # cheap next to the agents (a few minutes): the recipe of configs/teacher/default.yaml
  expert_episodes: 48
  dagger_rounds: 2
  dagger_episodes: 24
  epochs: 6                   # round 0, from scratch
  dagger_epochs: 2            # each DAgger round, warm-started at the lower dagger_lr
  store_every: 5
  max_episode_steps: 250
distill_data:
  episodes: 18
  max_steps: 250
  store_every: 5
  formats: [zarr]
  cameras: {width: 64, height: 48}
  lidar_max_points: 2048
train:
  max_steps: 60
  batch_size: 8
  threads: 1                  # torch intra-op threads per training process: on 2 shared cores 1 is fastest
  student: {use_cameras: true}
agents:                       # configs/distill/<name>.yaml
  - bc_student
  - student_frozen_teacher
  - driveadapter
  - wo_feature_alignment
  - wo_mask
  - wo_action_loss
  - wo_raw_bev_feature
  - unfrozen_teacher
eval:
  split: eval
  episodes: 6
  max_steps: 200
  reference_agents: [expert, teacher, teacher+rule]
preview: {scenario: intersection-left, seed: 3, max_steps: 250, every: 2}
