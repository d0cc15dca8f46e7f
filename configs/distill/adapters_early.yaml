# Table 5: adapters at the early stage only (after the six conv maps)
base: driveadapter.yaml
name: adapters_early
description: "Table 5: adapter at early stage (2D maps only)"
adapters: early
