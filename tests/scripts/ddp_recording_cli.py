"""`drivekit` under torchrun, recording which dataset rows each rank's loaders read inside distill.train.train().

Run as `python -m torch.distributed.run ... tests/scripts/ddp_recording_cli.py distill train ...` with DDP_RECORD_DIR set:
every rank writes DDP_RECORD_DIR/rank<R>.json = {"train": [[episode_id, row], ...] per batch, "val": ...}.
Only the loaders' batch samplers are wrapped; the training itself is the real CLI.
"""
import atexit
import json
import os
import sys
from pathlib import Path

# run as a file, outside pytest: the checkout's packages and tests/ (for tests/helpers/) go on sys.path here
ROOT = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import distill.train as train_mod  # noqa: E402

from helpers.loader_recording import recording_loader  # noqa: E402

RECORD = {"train": [], "val": []}


def _dump():
    out = Path(os.environ["DDP_RECORD_DIR"]) / f"rank{os.environ.get('RANK', '0')}.json"
    out.write_text(json.dumps(RECORD))


train_mod.DataLoader = recording_loader(train_mod, RECORD)
atexit.register(_dump)

if __name__ == "__main__":
    from cli.main import app

    app(prog_name="drivekit")
