# The paper's Tables 1, 4 and 5 on our benchmark, in a CPU-sized compute profile (2 cores, about two hours).
# The structure is the paper's: student -> BEV feature -> an adapter after every tap of the frozen Roach teacher,
# feature alignment masked on rule-override frames, action loss through the frozen head. What is smaller than the
# recipes in configs/distill/ (the paper-size profile, kept for bigger machines):
#   - the BEV layout roach15-144: the same 38.4 m window and 15 channels at 144 px instead of 192 (0.56x pixels);
#     the teacher is trained on it from scratch, so nothing else about Roach changes
#   - the student grid 0.8 m/cell, a 16-channel raw BEV feature and half-width raw-feature convs (train.student,
#     train.adapter below); short runs of batch 8, two agents trained at a time, one torch thread each
# `drivekit study --scale K` multiplies episode counts and training steps.
name: study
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
  dagger_rounds: 6
  dagger_episodes: 54
  epochs: 10                  # round 0, from scratch
  dagger_epochs: 4            # each DAgger round, warm-started at the lower dagger_lr
  store_every: 3
  max_episode_steps: 450      # no scenario runs longer (duration_s <= 45 s at 10 Hz)
  # after the rounds, every round's teacher drives alone on 9 val episodes (1 of each scenario); the best round is
  # every row's teacher (distill/choose.py). On the 3-round teacher of the shared-student pilot the rounds drove
  # 29.6, 35.6, 53.5 and 75.6 DS on 27 val episodes: the last was the best there. 9 rather than 18 episodes keeps
  # the stage near 6 min here (7 rounds)
  choose: {episodes: 9, split: val}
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
  # checkpoints hold an exponential moving average of the weights (decay 0.98: about the last 50 steps)
  optim: {lr: 1.0e-3, warmup_steps: 20, ema_decay: 0.98}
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
  # no checkpoint choice (train.choose): every row drives its run's weight average at step 240. Choosing among 3
  # kept checkpoints on 9 val episodes each would add about 20 min here (9 runs x 3 checkpoints); the pilots
  # found within-run swings of up to 35 DS between checkpoints without the average (checkpoint-choice) and a
  # lift of the two weak runs with it (weight-average-vs-step-240), each over 3 runs inside noise
  per_agent:
    bc_student: {student_gradient: all}   # it predicts actions, not a BEV: the action loss is what trains it
  # not used here yet: `seeds: 3` with `choose_seed: {episodes: 18}` evaluates, per row, the one of three trainings
  # that drives best on 18 val episodes (about 1 min a training here). On the seed-1 teacher DriveAdapter's chosen
  # training drove 60.5 DS, 62% of its teacher + rule (results/study-pilots/teacher-seed1-all-rows)
agents:                       # configs/distill/<name>.yaml
  - bc_student
  - student_frozen_teacher
  - driveadapter
  - wo_feature_alignment
  - wo_mask
  - wo_action_loss
  - adapters_early            # Table 5: adapters after the six conv blocks only
  - adapters_late             # Table 5: adapters after the latent and the policy head only
  - adapters_late_identity    # the same, each adapter starting as the identity (not in the paper)
  - wo_raw_bev_feature
  - unfrozen_teacher
# Student DAgger (not in the paper; distill/student_dagger.py): DriveAdapter drives 36 train episodes (the teacher +
# rule on 30% of the steps), the teacher labels every stored state, and the recipe is trained again from scratch on
# the distillation data and those episodes; a second round does the same with that student. On a 3-round teacher
# one round gave +15.6 [8.9, 22.6] DS over 45 paired episodes, one training run per arm
# (results/study-pilots/student-dagger-vs-driveadapter). Rows NAME + student DAgger (1 round) for DriveAdapter and
# for the identity-initialised late adapters, whose failure is standing still (stuck or out of time in 47 of 135
# pilot episodes): states its own driving reaches, labelled by the teacher + rule
student_dagger: {agents: [driveadapter, adapters_late_identity], episodes: 36, teacher_prob: 0.3, rounds: 1}
eval:
  split: eval
  episodes: 45                # 5 seeds of each of the 9 scenarios
  max_steps: 450              # the scenarios' own time limits decide; the cap cuts no route short
  reference_agents: [expert, teacher, teacher+rule]
  agents_with_rule: [driveadapter, driveadapter+sdagger1, adapters_late_identity]
  # A minus B per episode, beside the deltas against DriveAdapter: what the student's BEV costs the frozen teacher, and
  # the identity-initialised late adapters against their starting point (the student + frozen teacher), against
  # the default init, and with the rule against the teacher + rule
  pairs:
    - [student_frozen_teacher, teacher]
    - [adapters_late_identity, student_frozen_teacher]
    - [adapters_late_identity, adapters_late]
    - [adapters_late_identity+rule, teacher+rule]
preview: {scenario: intersection-left, seed: 3, max_steps: 250, every: 2}
