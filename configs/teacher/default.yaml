# Behaviour cloning of the rule-based expert on the privileged BEV (roach15), then DAgger rounds
# (distill/teacher/train.py, distill/teacher/dagger.py; `drivekit teacher dagger --out DIR` runs it all).
# Sized for a 2-core CPU: about 36 + 2 x 18 train-split episodes and ~10 k stored frames in all.
# (Roach itself is trained by PPO for ~1e7 steps; PPO fine-tuning is a later step of this project.)
name: teacher_bc
description: "Roach-architecture teacher: BC on 36 expert episodes, then 2 DAgger rounds of 18 episodes"
bev_layout: roach15
seed: 0
# --- data: BEV-only frames, rule on, stored at 5 Hz of the 10 Hz policy
expert_episodes: 36
dagger_rounds: 2
dagger_episodes: 18
expert_prob: 0.5          # round 1: the expert drives half the steps; round r: 0.5 * 0.5^(r-1)
expert_prob_decay: 0.5
store_every: 2
# --- behaviour cloning
loss: kl                  # KL(target Beta around the expert action || teacher Beta); see train.py
target_concentration: 20.0
action_eps: 1.0e-3
entropy_weight: 1.0e-3
batch_size: 32
epochs: 4                 # round 0, from scratch
dagger_epochs: 2          # each DAgger round, warm-started on the aggregate ...
dagger_lr: 3.0e-4         # ... at a lower peak lr, no warmup (distill/teacher/dagger.py: warm_start_config)
val_fraction: 0.1
trim: true
checkpoint_every: 200
log_every: 10
optim:
  lr: 1.0e-3
  weight_decay: 1.0e-5
  schedule: cosine
  warmup_steps: 20
  final_lr_fraction: 0.1  # the cosine ends at a tenth of the peak lr
  grad_clip: 35.0
