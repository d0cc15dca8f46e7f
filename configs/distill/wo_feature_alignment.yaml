# Table 4: w/o feature alignment loss (adapters learn from the action loss only)
base: driveadapter.yaml
name: wo_feature_alignment
description: "Table 4: w/o feature alignment loss"
feature_alignment: false
