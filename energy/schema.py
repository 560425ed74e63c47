"""What a saved energy report (energy.json, `strl-energy report -o`) must hold before it is read
back (issue 29): `strl-energy reprice`, `strl.energy.report.reprice`/`side_from_report` and the
studies of strl.reports all check it against `ENERGY` with strl.schema's bounded loader, so a
hand-edited report is refused in one line naming the file and the field.

The schema types what the readers use: the priced side every reader shows (`energy`, the ANN
sides), and, for a report of schema 2 or 3, the counts that are priced again (layers, totals, the
model's config, the parameter count, a counted baseline's side).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from strl.schema import FRACTION_OR_NULL, INT, NONNEG, NONNEG_OR_NULL, POS, TEXT, check, load_json, named, obj

__all__ = ["ENERGY", "COUNTED", "load_report", "check_report"]

PRICED = named(obj(("joules_per_decision",), joules_per_decision=NONNEG, joules_total=NONNEG), 100)
ANN_SIDE = {"type": ["object", "null"], "properties": {"energy": PRICED}}
COUNTS = {"type": "object", "additionalProperties": NONNEG, "maxProperties": 1000,
          "description": "counts of at least 0"}
MODEL = obj(kind=TEXT, d_model=POS, n_layers=POS, n_heads=POS, d_hidden=POS, t_steps=POS, state_dim=POS,
            n_actions=POS, max_len=POS, max_timestep=POS, attention=TEXT, neuron=TEXT, variant=TEXT,
            act_bits={"type": ["integer", "null"], "minimum": 1, "maximum": 32},
            weight_bits={"type": ["integer", "null"], "minimum": 1, "maximum": 32})
# the ANN's counts in totals.ann_dense (strl.energy.hooks): dense MACs, the attention's, their zero-skipped parts
ANN_COUNTS = {**obj(("mac", "mac_attention"), mac=INT, mac_attention=INT, mac_nz=INT, mac_nz_attention=INT),
              "additionalProperties": NONNEG}
# a baseline counted beside the model (`strl-energy report --baseline`): its own side, priced again with it
# (a schema-2 report's lacks parameters and model: side_from_report says to count it again)
BASELINE_SIDE = {"type": ["object", "null"], "required": ["checkpoint", "kind", "counts", "totals", "tokens",
                                                          "trajectories"],
                 "properties": {"checkpoint": {"type": "string", "maxLength": 4096}, "kind": TEXT, "model": MODEL,
                                "parameters": INT, "counts": {**ANN_COUNTS, "required": ["mac"]},
                                "totals": COUNTS | {"additionalProperties": True}, "tokens": INT,
                                "trajectories": INT, "policy": {"type": "object"}, "uncounted": {"type": "array"}}}
ENERGY = obj(
    ("energy",),
    schema_version=POS, checkpoint={"type": "string", "maxLength": 4096}, kind=TEXT, split=TEXT, t_steps=POS,
    tokens=INT, trajectories=INT, energy=PRICED,
    ann_baseline={"type": ["object", "null"],
                  "properties": {"dense_same_network": ANN_SIDE, "zero_skip_same_network": ANN_SIDE,
                                 "checkpoint": BASELINE_SIDE}},
    pricing={"type": ["object", "null"], "required": ["dataflow", "memory", "ann"],
             "properties": {"dataflow": TEXT, "memory": TEXT, "ann": TEXT}},
    dataflow=obj(name=TEXT, memory_organisation=TEXT, parameters=INT),
    totals=obj(firing_rate=FRACTION_OR_NULL, ann_dense=ANN_COUNTS),
    layers={"type": "array", "maxItems": 100_000,
            "items": obj(("name", "kind"), name=TEXT, kind=TEXT, placement={"type": ["string", "null"]},
                         ac=INT, mac=INT, mac_nnz=INT,
                         energy_joules={"type": "object", "additionalProperties": NONNEG})},
    spike_budget=obj(firing_rate=FRACTION_OR_NULL, spikes_per_synapse_per_inference=NONNEG_OR_NULL),
    model=MODEL, uncounted={"type": "array"}, policy={"type": "object"}, dataset={"type": "object"})
# a report of schema 2 or 3 holds its counts, which are priced again (strl.energy.report.reprice)
ENERGY["if"] = {"required": ["schema_version"], "properties": {"schema_version": {"minimum": 2}}}
ENERGY["then"] = {"required": ["checkpoint", "kind", "model", "split", "t_steps", "tokens", "trajectories",
                               "layers", "totals", "dataflow", "uncounted"]}
AT_LEAST_1 = {"minimum": 1, "description": "a whole number of at least 1"}  # a price per decision divides by it
# what pricing a report again reads beyond that (strl.energy.report.side_from_report): a report of schema 2 or 3,
# with its ANN counts and its parameter count
COUNTED = {"allOf": [ENERGY, {"required": ["schema_version"],
                              "properties": {"schema_version": {"enum": [2, 3], "description": "2 or 3"},
                                             "tokens": AT_LEAST_1, "trajectories": AT_LEAST_1,
                                             "totals": {"required": ["ann_dense"]},
                                             "dataflow": {"required": ["parameters"]}}}]}


def check_report(d: Any, label: str = "energy report", counted: bool = False) -> dict[str, Any]:
    """`d` when it is an energy report (`counted`: one whose counts can be priced again), else a
    one-line `DataError` (`<label>: <field>: <what>`)."""
    return check(d, COUNTED if counted else ENERGY, label)


def load_report(path: str | Path, counted: bool = False) -> dict[str, Any]:
    """The energy report saved at `path` (`counted`: one to price again), bounded and checked
    (strl.schema.load_json): one line naming the file and the field for a bad one."""
    return load_json(Path(path), COUNTED if counted else ENERGY)
