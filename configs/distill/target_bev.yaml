# Table 6, "BEV Segmentation": the student's predicted BEV fed straight into the frozen teacher (no adapters),
# trained on segmentation alone. The paper reports the same 8.9 DS for Table 1's "Student Model + Frozen
# Roach" (student_frozen_teacher.yaml): the same setup.
base: driveadapter.yaml
name: target_bev
description: "Table 6: target BEV segmentation, fed to the frozen teacher without adapters"
target: bev
adapters: none
feature_alignment: false
action_loss: false
seg_loss: true
mask: false
