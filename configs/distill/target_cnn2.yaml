# Table 6, "CNN-2": the student regresses Roach's 2th conv map (tap cnn1; the paper counts convs from 1)
# from its raw BEV feature; the rest of the frozen teacher runs from there, no adapters. The regression is
# the smooth L1 of the feature alignment on that one tap, on every frame (no action loss to take over).
base: driveadapter.yaml
name: target_cnn2
description: "Table 6: target CNN-2 (tap cnn1), rest of the frozen teacher, no adapters"
target: cnn2
adapters: none
feature_alignment: true
action_loss: false
seg_loss: false
mask: false
