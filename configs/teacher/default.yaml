# Behaviour cloning of the rule-based expert on the privileged BEV (roach15), then DAgger rounds.
# (Roach itself is trained by PPO for ~1e7 steps; PPO fine-tuning is a later step of this project.)
name: teacher_bc
description: "Roach-architecture teacher, BC on the rule-based expert + 3 DAgger rounds"
bev_layout: roach15
batch_size: 64
epochs: 20
seed: 0
dagger_rounds: 3
dagger_episodes: 40
expert_prob: 0.5
expert_prob_decay: 0.5
action_eps: 1.0e-3
entropy_weight: 1.0e-3
scenarios: [highway, merge, intersection, roundabout]
optim:
  lr: 3.0e-4
  weight_decay: 1.0e-5
  schedule: cosine
  warmup_steps: 0
  grad_clip: 35.0
