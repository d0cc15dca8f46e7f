# Table 5: adapters at the late stage only (after latent and policy_head)
base: driveadapter.yaml
name: adapters_late
description: "Table 5: adapter at late stage (1D features only)"
adapters: late
