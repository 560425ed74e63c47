"""Export of trained STRL checkpoints to neuromorphic targets (NIR, ONNX, Lava netx) and the
bit-accurate fixed-point LIF simulator (docs/deploying.md). Imports `strl` only."""

__all__: list[str] = []
