"""What a results folder's JSON files must hold before any command reads them (issue 29): the folder
is input a user may have edited, truncated or borrowed, so every file the commands read back
(grid.json, each run's metrics.json, test_metrics.json and energy.json, baselines-<obs>.json, a
study's <study>.json, sweep.json) is checked on load, and a bad one is refused in one line naming
the file and the field (`grid.json: models.dt.kind: missing`), never a traceback.

The loader, its raw-bytes bounds and the schema building blocks are strl.schema's (jsonschema,
Draft 2020-12; why there); energy.json's schema is strl.energy.schema's, which strl-energy reads
its saved reports with too (re-exported here as `ENERGY`). The other files' schemas are here.
"""

from __future__ import annotations

from strl.energy.schema import ENERGY
from strl.schema import (
                         FRACTION,
                         FRACTION_OR_NULL,
                         INT,
                         INT_OR_NULL,
                         MAX_BYTES,
                         MAX_DEPTH,
                         MAX_STRING,
                         NAME,
                         NONNEG,
                         NONNEG_OR_NULL,
                         NUM,
                         NUM_OR_NULL,
                         POS,
                         TEXT,
                         check,
                         load_json,
                         nesting_depth,
                         scan,
)
from strl.schema import named as _named
from strl.schema import obj as _obj

__all__ = ["MAX_BYTES", "MAX_DEPTH", "MAX_STRING", "GRID", "METRICS", "TEST_METRICS", "ENERGY", "BASELINES",
           "STUDY", "MAZE2D_STUDY", "SWEEP", "NAME", "load_json", "scan", "nesting_depth", "check"]

ROW = _obj(("kind", "attention", "obs"), kind=TEXT, attention=TEXT, obs=TEXT, data=TEXT,
           model=_obj(prev_action_input={"type": "boolean"}, t_steps=POS, d_model=POS, n_layers=POS, n_heads=POS,
                      act_bits={"type": ["integer", "null"], "minimum": 1, "maximum": 32},
                      weight_bits={"type": ["integer", "null"], "minimum": 1, "maximum": 32}),
           train=_obj(spike_penalty=NUM))

GRID = _obj(("preset", "seeds", "models", "model_config", "data_config", "train_config"),
            preset=TEXT, seeds=POS, precision=TEXT, models=_named(ROW, 1000),
            model_config=_obj(("d_model", "n_layers", "n_heads", "t_steps"), d_model=POS, n_layers=POS, n_heads=POS,
                              t_steps=POS, attention_scale=TEXT),
            data_config=_obj(("n_mazes", "size", "t_max"), n_mazes=POS, size=POS, t_max=POS),
            train_config=_obj(("epochs", "batch_size", "lr"), epochs=POS, batch_size=POS, lr=NUM,
                              max_steps=INT_OR_NULL),
            overrides={"type": "object", "propertyNames": NAME, "additionalProperties": INT_OR_NULL})

_EPOCH = ("epoch", "train_loss", "train_accuracy", "val_loss", "val_accuracy")
_EPOCH_FIELDS = dict(epoch=POS, step=INT, train_loss=NONNEG, train_accuracy=FRACTION, val_loss=NONNEG,
                     val_accuracy=FRACTION, seconds=NONNEG, train_spike_rate=FRACTION_OR_NULL)
EPOCH = _obj(_EPOCH + ("step",), **_EPOCH_FIELDS)  # a row of metrics.json (strl.train)
METRICS = {"type": "array", "items": EPOCH, "maxItems": 1_000_000}

CONFUSION = {"type": "array", "minItems": 4, "maxItems": 4,  # the maze's four actions (strl.maze.ACTION_NAMES)
             "items": {"type": "array", "minItems": 4, "maxItems": 4, "items": INT},
             "description": "a 4 x 4 matrix of counts"}
TEST_METRICS = _obj(
    ("test", "closed_loop"),
    test=_obj(("loss", "accuracy", "confusion", "path_fidelity"), loss=NONNEG, accuracy=FRACTION,
              confusion=CONFUSION, path_fidelity=FRACTION, split=TEXT, tokens=INT),
    closed_loop=_obj(("success_rate", "episodes", "t_max", "target_return"), success_rate=FRACTION, episodes=INT,
                     t_max=INT, target_return=NUM, spl=FRACTION_OR_NULL, path_length_ratio=NONNEG_OR_NULL,
                     normalized_score=NUM_OR_NULL),
    best_epoch=INT_OR_NULL)

BASELINES = _obj(("majority", "repeat", "table", "tokens"), majority=FRACTION, repeat=FRACTION, table=FRACTION,
                 tokens=INT)

STUDY = {"type": "object"}  # a study's file whose section declares no schema of its own
MAZE2D_STUDY = _obj(
    (), task=TEXT, blind_baselines_val={"type": "object", "additionalProperties": FRACTION},
    d4rl_reference={"type": "object", "additionalProperties": {
        "if": {"type": "object"}, "then": _obj(("normalized_score",), normalized_score=NUM)}},
    runs=_named(_obj(("history",), history={"type": "array", "items": _obj(_EPOCH, **_EPOCH_FIELDS),
                                            "maxItems": 1_000_000},
                     best_epoch=INT_OR_NULL,
                     closed_loop=_obj(("success_rate", "normalized_score"), success_rate=FRACTION,
                                      normalized_score=NUM)),
                1000))

SWEEP = _obj(("rows",), rows={"type": "array", "maxItems": 100_000, "items": _obj(
    ("name", "history"), name={"type": "string", "maxLength": 500},
    history={"type": "array", "maxItems": 1_000_000,
             "items": _obj(("step", "val_accuracy"), step=INT, val_accuracy=FRACTION)})})

