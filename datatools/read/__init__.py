"""Reading datasets for training: the torch Dataset, history windows, and chunk-aware samplers."""
from .dataset import PAD_SUFFIX, DriveDataset
from .samplers import ChunkBatchSampler
