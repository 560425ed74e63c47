"""strl: spiking transformers for offline reinforcement learning (STRL).

The model, the Decision Transformer baseline, the 21x21 maze benchmark, training and
evaluation. Its own modules import none of `strl.energy`, `strl.export` or `strl.reports` (installed
from the energy/, export/ and reports/ folders).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("strl-snn")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
