"""Defaults shared by the Python API and the command line, in one place (no imports).

The config's own defaults live in :mod:`coadapt.config.model`, the model itself.
"""

#: Seconds to wait for a Ray cluster's port before giving up.
CONNECT_TIMEOUT = 5.0
#: Ray retries of a shard whose worker died.
MAX_RETRIES = 3
#: Greedy episodes per seed of ``coadapt evaluate``, and the most it runs: they are one batch
#: in memory (a few GB at the bound for 10 seeds; greedy episodes of a deterministic world
#: are all the same anyway).
EVALUATION_EPISODES = 100
MAX_EVALUATION_EPISODES = 10_000
#: Frames per second of ``coadapt render``'s GIF.
GIF_FPS = 3
