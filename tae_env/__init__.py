"""tae-stress: closed-loop stress testing with TAE-driven highway-env traffic.

The command line lives in :mod:`tae_env.cli` (``tae-stress --help``).
"""

__version__ = "0.1.0"
