# Table 6, "Action": a behaviour-cloning student with its own Roach-shaped head on its raw BEV feature;
# trained with the action KL (override frames: the rule's brake Beta as target). No teacher at run time.
base: driveadapter.yaml
name: target_action
description: "Table 6: target action (behaviour-cloning student with its own head)"
target: action
adapters: none
feature_alignment: false
action_loss: true
seg_loss: false
mask: false
