"""Run in LeRobot's own environment: load a local LeRobot dataset with LeRobotDataset and dump every item.

    python tests/scripts/lerobot_load.py ROOT REPO_ID OUT.npz [VIDEO_BACKEND]

Writes one stacked array per key (images as uint8 HWC), plus the metadata LeRobot derived, as JSON.
VIDEO_BACKEND is LeRobot's (default torchcodec, which decodes with the system FFmpeg)."""
import json
import sys

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

root, repo_id, out = sys.argv[1:4]
backend = sys.argv[4] if len(sys.argv) > 4 else "torchcodec"
ds = LeRobotDataset(repo_id, root=root, video_backend=backend)
items = [ds[i] for i in range(len(ds))]
arrays = {}
for key in items[0]:
    vals = [it[key] for it in items]
    if isinstance(vals[0], str):
        arrays[key] = np.array(vals)
        continue
    a = np.stack([v.numpy() for v in vals])
    if key in ds.meta.video_keys:
        a = np.clip(np.round(a.transpose(0, 2, 3, 1) * 255), 0, 255).astype(np.uint8)
    arrays[key] = a
meta = {"fps": ds.fps, "num_episodes": ds.num_episodes, "num_frames": ds.num_frames,
        "video_keys": list(ds.meta.video_keys), "camera_keys": list(ds.meta.camera_keys),
        "features": list(ds.features), "stats_keys": sorted(ds.meta.stats or {}),
        "episode_lengths": [int(x) for x in ds.meta.episodes["length"]], "video_backend": ds.video_backend}
np.savez(out, __meta__=np.array(json.dumps(meta)), **{k.replace("/", "|"): v for k, v in arrays.items()})
