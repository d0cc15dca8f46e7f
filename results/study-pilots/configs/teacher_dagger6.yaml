# Pilot teacher: the study's teacher (teacher_data_x2.yaml: 144 expert episodes, 3 DAgger rounds of 54) with three
# more DAgger rounds of 54 episodes, resumed from that teacher's run folder (rounds 0-3 are its own)
# (results/study-pilots/teacher-dagger6-vs-study-teacher*)
base: ../../../configs/teacher/default.yaml
bev_layout: roach15-144
expert_episodes: 144
dagger_rounds: 6
dagger_episodes: 54
epochs: 10
dagger_epochs: 4
store_every: 3
max_episode_steps: 450
