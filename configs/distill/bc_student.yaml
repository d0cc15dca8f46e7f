# The behaviour-cloning baseline (paper Fig. 1b): sensors -> action with the student's own head, the same
# model as Table 6's "Action" row (target_action.yaml), named for comparisons outside Table 6.
base: target_action.yaml
name: bc_student
description: "baseline: behaviour-cloning student (sensors -> action, own head)"
