# Table 5: adapters see only the teacher's features, not the student's raw BEV feature F
base: driveadapter.yaml
name: wo_raw_bev_feature
description: "Table 5: w/o raw BEV feature"
raw_bev_feature: false
