# Why the study's DriveAdapter stops (stuck in 30 of 45 episodes, while w/o action loss is stuck in none), and
# whether ChunkBatchSampler trains as well as uniform random batches. The study's teacher, data, steps and
# evaluation seeds; four DriveAdapter recipes that differ in one thing each, paired per episode:
#   driveadapter                 the study's recipe (chunk batches)
#   driveadapter_uniform         uniform random batches (torch RandomSampler's draw)
#   driveadapter_teacher_target  the teacher's own accel target on override frames, not the rule's brake
#   driveadapter_no_prev_action  the previous action (3 of the 6 measurements) not an input
#   drivekit study --experiment study-levers --out study-levers --results results/study-levers
base: study.yaml
name: study-levers
agents: [driveadapter, driveadapter_uniform, driveadapter_teacher_target, driveadapter_no_prev_action]
eval:
  reference_agents: [expert, teacher+rule]
  agents_with_rule: []
