"""strl: spiking transformers for offline reinforcement learning (STRL).

The model, the Decision Transformer baseline, the 21x21 maze benchmark, training and
evaluation. This package imports none of `energy`, `export` or `reports`.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("strl")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
