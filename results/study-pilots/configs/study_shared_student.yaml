# Pilot: the study's recipe, teacher and distillation data, with a shared student stage: the student + frozen
# teacher's run trains its student 1000 steps first (its student has no loss but segmentation), and DriveAdapter
# starts from that student, frozen, training only its adapters and heads for the study's 240 steps. In the study
# each BEV row trains its own student for 240 steps, and after 240 steps that student sees no vehicle (closed-loop
# IoU 0.00-0.01), after 1000 steps it does (0.49; results/study-pilots/closed-loop-bev)
# (results/study-pilots/shared-student-*). Its teacher: the study's recipe stopped after 3 of its 6 DAgger rounds.
name: study-shared-student
benchmark: default
workers: 2
bev_layout: roach15-144
teacher:                      # the recipe of configs/teacher/default.yaml with more data
  # twice the expert episodes of the first study teacher (72), a third DAgger round and longer training: alone
  # 46.0 -> 65.5 DS, +19.5 [6.4, 32.5] paired over 45 episodes, with the rule 57.4 -> 84.1, +26.7 [15.5, 37.9];
  # the first one stood still in roundabouts and intersections in 16 of 45 episodes, this one in none
  # (results/study-pilots/teacher-data-x2-vs-study-teacher*). Three more DAgger rounds (6 in all): alone 65.5 ->
  # 81.4, +15.8 [4.5, 26.8]; with the rule 84.1 -> 93.8, +9.7 [0.8, 18.8]
  # (results/study-pilots/teacher-dagger6-vs-study-teacher*). About 44 min on 2 cores
  expert_episodes: 144        # 16 per scenario
  dagger_rounds: 3             # the study's 6, cut for this pilot's time: its teacher is a study teacher stopped
                              # after its round 3 (the rounds are the study's own; a 6-round run's first 3)
  dagger_episodes: 54
  epochs: 10                  # round 0, from scratch
  dagger_epochs: 4            # each DAgger round, warm-started at the lower dagger_lr
  store_every: 3
  max_episode_steps: 450      # no scenario runs longer (duration_s <= 45 s at 10 Hz)
distill_data:
  episodes: 36                # 4 per scenario, driven by teacher + rule
  max_steps: 450
  store_every: 3
  formats: [zarr]
  cameras: {width: 64, height: 48}
  lidar_max_points: 2048
train:
  # 240 steps of batch 8 (less than one pass over the 36 episodes' frames). 480 steps lowered DriveAdapter's
  # validation loss (3.58 -> 3.15) but not its closed-loop DS: +0.9 [-5.6, 7.6] over 45 paired episodes, same
  # teacher and data (results/study-steps). The study-levers experiment found the rule's brake target and the
  # previous-action input were not why it fails either (results/study-levers).
  max_steps: 240
  batch_size: 8
  threads: 1                  # torch intra-op threads per training process
  parallel: 2                 # agents trained at a time (one process each)
  loader_workers: 1
  # the recipe's lr (1e-4) is for 60 epochs; a short run learns about twice as fast per step at 1e-3 (probe on
  # the study's own data: validation loss 3.71 after 120 steps at 1e-3, 3.67 after 240 at 1e-4). The cosine spans
  # the run's own steps.
  optim: {lr: 1.0e-3, warmup_steps: 20}
  student: {use_cameras: true, bev_res_m: 0.8, raw_channels: 16}
  # the dice term averages over the classes each sample's ground truth holds (the recipe's default averages over
  # all 23 seg classes, 12 of which highway-env never draws). After 240 steps the student + frozen teacher's
  # student saw no vehicle and no lane marking (IoU 0.00, road 0.66) with the default, and vehicles (t-1) at IoU
  # 0.16, lane markings at 0.16-0.20, road 0.70 with this (`drivekit distill eval-open`, 3 validation episodes;
  # two collections of this profile, each with its own teacher). Closed loop on one teacher's data, 45 paired
  # episodes, the frozen teacher on each student's BEV: +3.4 [-9.1, 15.7] DS, inside noise (24 collisions and 0
  # stuck with it, 17 and 15 without)
  loss: {seg_dice_classes: present}
  adapter: {raw_stack_channels: [16, 16, 32, 32, 64, 64], raw_proj_dim: 256}
  # only the segmentation loss trains the students (the predicted BEV and the raw feature enter the adapters
  # detached); the paper's recipe lets the alignment and action losses reach the student too. On the study's
  # teacher and data (85af988), 45 paired episodes: DriveAdapter 16.0 -> 39.5 DS, +23.5 [14.7, 33.0], off-road in
  # 10 episodes instead of 39 (results/study-pilots/student-gradient-seg-vs-all). The student + frozen teacher
  # has no other loss, so this changes nothing for it
  recipe: {student_gradient: seg}
  shared_student: {agent: student_frozen_teacher, max_steps: 1000}
agents:
  - student_frozen_teacher
  - driveadapter
eval:
  split: eval
  episodes: 45                # 5 seeds of each of the 9 scenarios
  max_steps: 450              # the scenarios' own time limits decide; the cap cuts no route short
  reference_agents: []
  agents_with_rule: []
