"""Episode storage (HDF5, robomimic layout), demo collection, chunk windows, normalisation."""

from chunkrl.data.collect import CollectConfig, collect_demos
from chunkrl.data.episodes import Episode
from chunkrl.data.hdf5 import read_episodes, read_meta, write_episodes
from chunkrl.data.normalizer import Normalizer
from chunkrl.data.windows import ChunkWindows, make_chunk_windows

__all__ = [
    "ChunkWindows",
    "CollectConfig",
    "Episode",
    "Normalizer",
    "collect_demos",
    "make_chunk_windows",
    "read_episodes",
    "read_meta",
    "write_episodes",
]
