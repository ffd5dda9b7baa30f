"""Episode readers (LIBERO / robomimic HDF5, LeRobotDataset v3), the episode index, and the embedding cache."""

from robomutual.data.demo import Demo
from robomutual.data.episodes import EpisodeRef, FrameReader, demo_for, index_episodes, open_demos
from robomutual.data.lerobot_v3 import read_lerobot
from robomutual.data.libero_hdf5 import read_libero_hdf5

__all__ = ["Demo", "EpisodeRef", "FrameReader", "demo_for", "index_episodes", "open_demos", "read_lerobot",
           "read_libero_hdf5"]
