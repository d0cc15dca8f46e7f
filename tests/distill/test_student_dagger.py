"""Student DAgger: the student drives (mixed with the teacher + rule), the teacher labels, the episodes join the data."""
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.main import app
from datatools.collect import CollectConfig, EpisodeRunner, plan_episodes
from datatools.collect.baselines import ConstantPolicy
from datatools.read import DriveDataset
from datatools.store import open_dataset
from distill.student_dagger import collect_student_dagger
from distill.teacher.checkpoint import checkpoint_sha256
from distill.train import train
from schemas.errors import NotFoundError, TeacherMismatchError

from helpers.training import SMALL, tiny_config

FAST = dict(workers=0, threads=1, progress=False, val_fraction=0.0)


class FrameList:
    def __init__(self):
        self.frames = []

    def begin_episode(self, meta):
        pass

    def write_frame(self, frame):
        self.frames.append(frame)

    def end_episode(self, outcome):
        pass

    def abort_episode(self):
        pass


class FullThrottleLabelBrakeDrive(ConstantPolicy):
    """Labels every state with full throttle, but has the simulator brake: what a DAgger learner's action does."""

    def act(self, obs):
        out = super().act(obs)
        out.applied_native = np.array([-1.0, 0.0], np.float32)
        return out


def test_the_collector_applies_the_learners_action_and_stores_the_policys_labels():
    cfg = CollectConfig(schema=SMALL.with_(taps=()), max_steps=25, store_every=1, use_rule=False)
    plan = plan_episodes([("highway", 5)])[0]
    runs = {}
    for name, policy in (("labels", ConstantPolicy(1.0, 0.0)), ("learner", FullThrottleLabelBrakeDrive(1.0, 0.0))):
        sink = FrameList()
        EpisodeRunner(cfg, policy).run(plan, sink)
        runs[name] = sink.frames
    speed = {k: np.array([np.hypot(*f["ego.velocity"]) for f in fr]) for k, fr in runs.items()}
    # the same labels in both runs: full throttle, as the policy said
    for fr in runs.values():
        assert all(np.allclose(f["action.teacher_native"], [1.0, 0.0]) for f in fr)
        assert all(np.allclose(f["action.final_native"], [1.0, 0.0]) for f in fr)
    # but the learner's brake was applied: it slows down, the labelling policy alone speeds up
    assert speed["learner"][-1] < speed["learner"][0] - 1.0
    assert speed["labels"][-1] > speed["learner"][-1] + 2.0


@pytest.fixture(scope="module")
def student_and_data(collection, tmp_path_factory):
    base = tmp_path_factory.mktemp("sdagger")
    train(tiny_config(epochs=1), collection.root, collection.teacher, base / "run", max_steps=2, **FAST)
    return base / "run", collection


def test_a_round_adds_teacher_labelled_student_driven_episodes(student_and_data, tmp_path):
    run, col = student_and_data
    data = tmp_path / "ds"
    shutil.copytree(col.root, data)
    before = open_dataset(data)
    n_before = before.episodes.num_rows
    for prefix, p in (("drive-", 0.0), ("teach-", 1.0)):
        s = collect_student_dagger(data, run, col.teacher, episodes=1, teacher_prob=p, workers=1, prefix=prefix,
                                   max_steps=30, progress=False)
        assert s.done == 1 and s.failed == 0
    ds = open_dataset(data)
    ids = ds.episodes.column("episode_id").to_pylist()
    assert ds.episodes.num_rows == n_before + 2
    new = sorted(i for i in ids if i.startswith(("drive-", "teach-")))
    assert [i.split("-", 1)[1] for i in new[:1]] == [i.split("-", 1)[1] for i in new[1:]]  # the same plan twice
    # the run is on record, with the student it drove with
    runs = ds.manifest.collector["runs"]
    assert [r["collector"]["policy"] for r in runs[-2:]] == ["student-dagger", "student-dagger"]
    assert [r["collector"]["teacher_prob"] for r in runs[-2:]] == [0.0, 1.0]
    assert runs[-1]["collector"]["student"]["sha256"] and runs[-1]["teacher_sha256"] == checkpoint_sha256(col.teacher)

    fields = ["ego.pose", "teacher.cnn5", "teacher.alpha", "action.teacher_native", "rule_override"]
    got = {}
    for prefix in ("drive-", "teach-"):
        rows = DriveDataset(data, fields=fields, episodes=[i for i in new if i.startswith(prefix)])
        got[prefix] = rows.__getitems__(list(range(len(rows))))
    # the student drove one, the teacher + rule the other: from the same start, different paths
    pose = {k: np.stack([s["ego.pose"] for s in v]) for k, v in got.items()}
    n = min(len(pose["drive-"]), len(pose["teach-"]))
    assert n >= 3 and not np.allclose(pose["drive-"][:n], pose["teach-"][:n], atol=1e-3)
    # both stored the teacher's labels: taps and Beta parameters from the teacher network, not zeros
    for v in got.values():
        assert all(np.abs(s["teacher.cnn5"]).sum() > 0 and (s["teacher.alpha"] > 0).all() for s in v)

    # and the grown dataset trains
    summary = train(tiny_config(epochs=1), data, col.teacher, tmp_path / "again", max_steps=1, **FAST)
    assert summary.step == 1


def test_bad_input_gives_one_clear_line(student_and_data, tmp_path):
    run, col = student_and_data
    cli = CliRunner()
    r = cli.invoke(app, ["distill", "dagger", "--data", str(col.root), "--student", str(tmp_path / "nope"),
                         "--teacher", str(col.teacher), "--episodes", "1", "--quiet"])
    assert r.exit_code == NotFoundError.exit_code and "student checkpoint" in r.output and "not found" in r.output
    assert "Traceback" not in r.output and len(r.output.strip().splitlines()) == 1
    other = tmp_path / "other.pt"
    from helpers.training import random_teacher
    random_teacher(other, seed=5)
    data = tmp_path / "ds"
    shutil.copytree(col.root, data)
    r = cli.invoke(app, ["distill", "dagger", "--data", str(data), "--student", str(run),
                         "--teacher", str(other), "--episodes", "1", "--quiet"])
    assert r.exit_code == TeacherMismatchError.exit_code and "featurized with a teacher" in r.output
    assert "Traceback" not in r.output
    assert open_dataset(data).episodes.num_rows == open_dataset(col.root).episodes.num_rows  # nothing added
