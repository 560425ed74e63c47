"""Route a fixed-point model's LIFs through netx segments (`strl.export.loihi.netx.NetxSegment`).

`SegmentRouter` is what each family's Lava run (the `lava` entry of `strl.export.loihi.families.FIXED_POINT`)
calls in place of the fixed-point simulator's LIF: the first LIF of a segment sends the segment's
input to a `SegmentRunner` (lava-nc, or our simulator: `strl.export.loihi.lava_model`), and the spikes of
the segment's later layers wait until the model asks for them. numpy only: the segments are
passed in, so this module (and the family modules that use it) never imports the netx writer.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

__all__ = ["SegmentRunner", "SegmentRouter"]

# (segment, x (tokens, T_s, n_in)) -> spikes per layer
SegmentRunner = Callable[[Any, np.ndarray], list[np.ndarray]]


class SegmentRouter:
    """Runs a model's LIFs through its netx segments: the first LIF of a segment sends the
    segment's input (spikes or graded integers, (T, N, n_in)) to `runner`; the spikes of the
    segment's later layers are kept until the fixed-point model asks for them."""

    def __init__(self, runner: SegmentRunner, segments: Iterable[Any]) -> None:
        self.runner = runner
        self.segments = {s.layers[0].lif: s for s in segments}
        self.later: dict[str, np.ndarray] = {}
        self.ran: set[str] = set()  # the LIFs whose spikes came from the runner so far

    def covers(self, lif: str) -> bool:
        return lif in self.segments or lif in self.later

    def is_first(self, lif: str) -> bool:
        return lif in self.segments

    def run(self, lif: str, x: np.ndarray) -> np.ndarray:
        """Spikes (T, N, n) bool of `lif`; x is its segment's input (ignored for a later layer)."""
        if lif in self.later:
            return self.later.pop(lif)
        seg = self.segments[lif]
        outs = self.runner(seg, np.ascontiguousarray(x.transpose(1, 0, 2)))  # token-major, T_s steps each
        spikes = [o.transpose(1, 0, 2) for o in outs]
        self.later.update({layer.lif: s for layer, s in zip(seg.layers[1:], spikes[1:])})
        self.ran.update(layer.lif for layer in seg.layers)
        return spikes[0]
