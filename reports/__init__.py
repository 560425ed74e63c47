"""Tables, plots and rendered reports from saved result files. Imports strl, energy, export."""

__all__: list[str] = []
