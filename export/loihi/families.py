"""Every spiking family's Loihi export, one registry: `FIXED_POINT` (family name -> `FixedPointFamily`).

`strl.families.FAMILIES` says what a family is; this says how it runs in Loihi integers: its
quantiser, its fixed-point forward pass (`--to fixed-point`, `strl.export.loihi.fixed_strl.compare`),
its Lava run (`--to lava`, `strl.export.loihi.lava_model`), and, through its quantised form, the
integers of its quantised NIR graph (`--to nir --quantized`, `strl.export.nir.writer.quantized_graph`).
The netx segments (`strl.export.loihi.netx`) follow from the family's layer graph. Only this module and
each family's own fixed-point module name a family; every other exporter asks `fixed_point_family`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from torch import nn

from strl.errors import ConfigError
from strl.export.loihi.fixed_paper import FixedPointSTRL, NetxSTRL
from strl.export.loihi.fixed_sd import FixedPointSpikeDriven, NetxSpikeDriven, quantize_spike_driven
from strl.export.loihi.quantize import quantize_model
from strl.families import family_of

__all__ = ["FixedPointFamily", "FIXED_POINT", "fixed_point_family"]


@dataclass(frozen=True)
class FixedPointFamily:
    """How one model family (`strl.families`) runs in Loihi integers.

    To add one: write the family's fixed-point module (as `strl.export.loihi.fixed_sd`) with
      * the quantiser: model -> its quantised form, which has `layers` (every LIF of the family's
        graph as a `QuantLayer`; a LIF it does not know is a `QuantizationError`), `layer(lif)`,
        `report_rows()`, `save(out_dir, force)` and the `NirIntegers` methods `nir_lif(name)` and
        `nir_linear(name)` (`strl.export.loihi.quantize`; without them `--to nir --quantized` refuses it);
      * the fixed-point forward pass, called like the float model, with `spikes` and `clipped`;
      * its Lava run: the pass with every LIF on its netx segment (an `strl.export.loihi.router.SegmentRouter`);
    then add its entry to `FIXED_POINT` below. tests/test_families.py exports every family to every
    target; tests/test_fixed_sd.py, test_quantize.py and test_export_netx.py check the integers.
    """

    quantize: Callable[[nn.Module], Any]  # model -> its quantised form
    model: Callable[..., Any]  # (model, quantized, *, backend) -> the fixed-point forward pass
    lava: Callable[..., Any] | None = None  # (model, quantized, runner, segments) -> the pass on netx segments


FIXED_POINT: dict[str, FixedPointFamily] = {
    "strl": FixedPointFamily(quantize_model, FixedPointSTRL, NetxSTRL),
    "spike-driven": FixedPointFamily(quantize_spike_driven, FixedPointSpikeDriven, NetxSpikeDriven),
}


def fixed_point_family(cfg: Any) -> FixedPointFamily:
    """The fixed-point entry of cfg's family; a family without one is refused in one line."""
    fam = family_of(cfg)
    if fam.name not in FIXED_POINT:
        raise ConfigError(f"the {fam.label} has no Loihi fixed-point form (families with one: "
                          f"{', '.join(FIXED_POINT)})")
    return FIXED_POINT[fam.name]
