# Table 4: w/o mask for feature alignment (override frames aligned too, as the public release does)
base: driveadapter.yaml
name: wo_mask
description: "Table 4: w/o mask for feature alignment"
mask: false
