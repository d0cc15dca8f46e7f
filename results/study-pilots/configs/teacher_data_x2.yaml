# Pilot teacher: the study teacher of 36ec43d with twice the expert data, a third DAgger round and longer training
# (results/study-pilots/teacher-data-x2-vs-study-teacher*)
base: ../../../configs/teacher/default.yaml
bev_layout: roach15-144
expert_episodes: 144
dagger_rounds: 3
dagger_episodes: 54
epochs: 10
dagger_epochs: 4
store_every: 3
max_episode_steps: 450
