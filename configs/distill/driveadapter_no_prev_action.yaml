# DriveAdapter that does not read its previous action: the first three Roach measurements (previous throttle,
# steer, brake) are 0 in training and in closed loop. A policy that sees its own last brake can learn "braked ->
# keep braking" from the rule's consecutive override frames (the copycat / inertia problem) and stay stopped.
base: driveadapter.yaml
name: driveadapter_no_prev_action
description: "DriveAdapter, previous action not an input"
previous_action_input: false
