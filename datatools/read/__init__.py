"""Reading datasets for training: the torch Dataset, history windows, and chunk-aware samplers."""
from .dataset import NONFINITE_POLICIES, PAD_SUFFIX, DriveDataset, Sample, Samples, SkippedBatch, drive_collate
from .arenas import with_lease
from .samplers import BATCH_SAMPLERS, ChunkBatchSampler, UniformBatchSampler
