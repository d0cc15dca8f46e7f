"""Helpers shared by the test folders, imported as `helpers.<module>` (pyproject's pytest `pythonpath` puts
tests/ on sys.path, so every folder imports them alike):

- `helpers.store`: a small frame schema, synthetic episodes, a writer loop and field comparison (storage tests);
- `helpers.training`: the small real collection driven by a random teacher, tiny distill recipes;
- `helpers.view`: a small real MCAP drive for the viewer and export tests;
- `helpers.loader_recording`: records which dataset rows distill.train's loaders read.

`ROOT` is the repository's root, `SCRIPTS` the folder of the scripts tests run as files (tests/scripts/).
"""
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = ROOT / "tests" / "scripts"
