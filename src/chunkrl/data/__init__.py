"""Episode storage (HDF5, robomimic layout), chunk windows, normalisation.

`chunkrl.data.collect` (scripted demos into a dataset) is a pipeline over envs and experts;
it is not imported here, so `policies/` can use the normaliser without pulling in the envs.
"""

from chunkrl.data.episodes import UNKNOWN_SEED, Episode
from chunkrl.data.hdf5 import read_episodes, read_meta, write_episodes
from chunkrl.data.normalizer import Normalizer
from chunkrl.data.windows import ChunkWindows, make_chunk_windows

__all__ = [
    "ChunkWindows",
    "Episode",
    "Normalizer",
    "UNKNOWN_SEED",
    "make_chunk_windows",
    "read_episodes",
    "read_meta",
    "write_episodes",
]
