"""The Roach teacher: network with taps, checkpoint I/O, and a Policy wrapper for the collector."""
from .model import RoachNet, RoachConfig, count_parameters
from .checkpoint import (save_teacher, load_teacher, checkpoint_sha256, check_teacher_matches, TeacherCheckpoint,
                         CheckpointError)
