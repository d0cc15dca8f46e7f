"""Looking at datasets: info tables, frame pictures, episode videos."""
from .info import DatasetInfo, dataset_info
from .render import bev_colour, export_episode_video, render_frame_grid, save_png
