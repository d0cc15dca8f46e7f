# Table 5: the teacher is trained too (catastrophic forgetting of the RL teacher)
base: driveadapter.yaml
name: unfrozen_teacher
description: "Table 5: unfrozen teacher model"
freeze_teacher: false
