# Table 4: w/o action loss (adapters learn to reproduce the teacher's features only)
base: driveadapter.yaml
name: wo_action_loss
description: "Table 4: w/o action loss"
action_loss: false
