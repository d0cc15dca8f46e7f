# Table 6, "Latent": the student regresses the teacher's 256-d latent from its raw BEV feature and the frozen
# measurement encoding; the frozen policy head and action heads run from there, no adapters.
base: driveadapter.yaml
name: target_latent
description: "Table 6: target latent, frozen policy head from there, no adapters"
target: latent
adapters: none
feature_alignment: true
action_loss: false
seg_loss: false
mask: false
