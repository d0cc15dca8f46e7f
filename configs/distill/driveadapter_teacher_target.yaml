# DriveAdapter whose action loss keeps the teacher's own acceleration Beta on rule-override frames, instead of
# the rule's brake (alpha 0.8, beta 5.5): does the brake target teach the student to stop where it should not?
base: driveadapter.yaml
name: driveadapter_teacher_target
description: "DriveAdapter, the teacher's own action target on override frames"
loss:
  override_accel_beta: null
