# The smallest run of the whole pipeline: what the end-to-end test drives (tests/repo/test_demo.py).
name: tiny
benchmark: smoke
workers: 2
teacher:
  expert_episodes: 2
  dagger_rounds: 0
  dagger_episodes: 0
  epochs: 1
  store_every: 5
  max_episode_steps: 40
  choose: {episodes: 1}       # every round's teacher drives 1 val episode alone; the best is the study's teacher
  seeds: 2                    # two teachers (seeds 0 and 1), the one whose chosen round drove best is every row's
distill_data:
  episodes: 2
  max_steps: 30
  store_every: 5
  formats: [zarr, mcap]
  cameras: {width: 32, height: 24}
  lidar_max_points: 256
train:
  max_steps: 3
  batch_size: 4
  # the study profile's sizes (configs/experiments/study.yaml): a coarse student grid, a narrow raw feature
  student: {use_cameras: true, bev_res_m: 0.8, raw_channels: 16}
  adapter: {raw_stack_channels: [16, 16, 32, 32, 64, 64], raw_proj_dim: 256}
  loss: {seg_dice_classes: present}
  recipe: {student_gradient: seg}
  # the student + frozen teacher's run first (its own length), then DriveAdapter on its student, frozen
  shared_student: {agent: student_frozen_teacher, max_steps: 4}
  choose: {checkpoints: 2, episodes: 1}  # each run keeps 2 checkpoints; the better on 1 val episode is evaluated
agents: [student_frozen_teacher, driveadapter]
student_dagger: {agents: [driveadapter], episodes: 1, rounds: 2}
eval:
  split: eval
  episodes: 2
  max_steps: 30
  reference_agents: [teacher+rule]
  agents_with_rule: [driveadapter+sdagger2]
  pairs: [[driveadapter+sdagger2+rule, teacher+rule]]
  videos: 1
preview: {scenario: highway, seed: 0, max_steps: 12, every: 2}
