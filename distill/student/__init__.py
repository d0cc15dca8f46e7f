"""Student: sensors (LiDAR sweeps, cameras with their calibration) -> BEV segmentation + raw BEV feature F."""
from .model import StudentBEV, seg_to_teacher_bev, student_fields, check_sensor_only
from .geometry import BevGrid, previous_pose_from_odometry, warp_bev
