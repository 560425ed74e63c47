"""Energy accounting for STRL checkpoints: spike and synaptic-operation counting, hardware cost
profiles and energy reports (docs/energy.md). Imports `strl`, never `export` or `reports`."""

__all__: list[str] = []
