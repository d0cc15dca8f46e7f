"""Record which dataset rows distill.train.train()'s loaders read: its DataLoader is wrapped so that each
loader's batch sampler reports every batch, as [(episode_id, global row), ...], before the loader reads it.
Used in-process (tests/distill/test_train.py, with monkeypatch) and under torchrun (tests/scripts/ddp_recording_cli.py)."""


class RecordedBatches:
    def __init__(self, sampler, dataset, into: list):
        self.sampler, self.dataset, self.into = sampler, dataset, into

    def __iter__(self):
        ids = self.dataset.ds.index["episode_id"].to_numpy(zero_copy_only=False)
        for b in self.sampler:
            rows = self.dataset.global_rows(b)
            self.into.append(list(zip(ids[rows].tolist(), rows.tolist())))
            yield b

    def __len__(self):
        return len(self.sampler)


def recording_loader(train_mod, record: dict):
    """A stand-in for train_mod.DataLoader: the real DataLoader, its batches recorded into record["train"]
    (the training loader, whose sampler is EpochBatches) or record["val"]."""
    real_loader = train_mod.DataLoader

    def loader(dataset, batch_sampler, **kw):
        kind = "train" if isinstance(batch_sampler, train_mod.EpochBatches) else "val"
        return real_loader(dataset, batch_sampler=RecordedBatches(batch_sampler, dataset, record[kind]), **kw)

    return loader
