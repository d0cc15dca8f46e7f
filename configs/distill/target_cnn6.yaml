# Table 6, "CNN-6": the student regresses Roach's 6th conv map (tap cnn5; the paper counts convs from 1)
# from its raw BEV feature; the rest of the frozen teacher runs from there, no adapters. The regression is
# the smooth L1 of the feature alignment on that one tap, on every frame (no action loss to take over).
base: driveadapter.yaml
name: target_cnn6
description: "Table 6: target CNN-6 (tap cnn5), rest of the frozen teacher, no adapters"
target: cnn6
adapters: none
feature_alignment: true
action_loss: false
seg_loss: false
mask: false
