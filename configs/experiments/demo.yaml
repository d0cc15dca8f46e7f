# The README's first command: the whole pipeline at the smallest size that still shows every step
# (a few minutes on a 2-core CPU). Every count is multiplied by --scale.
name: demo
benchmark: smoke
workers: 2
teacher:                      # distill/teacher/dagger.py run_dagger
  expert_episodes: 6
  dagger_rounds: 0
  dagger_episodes: 0
  epochs: 3
  max_episode_steps: 150
distill_data:                 # collected with the frozen teacher + rule, sensors and taps on
  episodes: 6
  max_steps: 120
  store_every: 5
  formats: [zarr, mcap]       # the MCAP copy is made by a lossless convert
  cameras: {width: 64, height: 48}
  lidar_max_points: 2048
train:                        # distill/train.py, per agent
  max_steps: 20
  batch_size: 8
  threads: 1
  student: {use_cameras: true}
agents: [driveadapter]
eval:
  split: eval
  episodes: 6
  max_steps: 150
  reference_agents: [expert, teacher, teacher+rule]
  videos: 1                   # the first eval episode of each trained agent as mp4 (eval/<agent>/videos/)
preview: {scenario: intersection-left, seed: 3, max_steps: 150, every: 2}
