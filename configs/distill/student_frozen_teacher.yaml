# Table 1, "Student Model + Frozen Roach": the student's predicted BEV fed to the frozen teacher with no
# adapters (the paper's 8.9 DS, the same as Table 6's BEV row, target_bev.yaml).
base: target_bev.yaml
name: student_frozen_teacher
description: "Table 1: student predicted BEV fed to the frozen teacher, no adapters"
