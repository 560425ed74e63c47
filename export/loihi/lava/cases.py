"""Random Dense + LIF chain cases for the bit-exactness contract with lava-nc, and their npz form.

numpy (and the torch-free `strl.export.loihi.fixed_point`, `strl.export.loihi`) only: both the main environment
and the Python 3.10 Lava environment import this file (`strl.export.loihi.lava.reference` reads the cases
with `load_cases`). One npz holds any number of cases
under keys `c<k>/x` (T, n_in), `c<k>/l<i>/<field>` for each layer field, and, once Lava has run
them, `c<k>/l<i>/{u,v,s}` (T, n_i). Raw weights are stored as given to Lava's Dense: they may lie
outside the 8-bit range or off the truncation grid, and both sides clip and truncate them.

Regenerate the committed golden vectors (tests/golden/lava_fixed_pt.npz) with:

    make lava-env
    .venv-lava/bin/python -m strl.export.loihi.lava.cases --seed 0 --cases 24 -o /tmp/strl_cases.npz
    .venv-lava/bin/python -m strl.export.loihi.lava.reference /tmp/strl_cases.npz tests/golden/lava_fixed_pt.npz

The file holds 24 `random_cases` followed by the 5 `edge_cases`. Random case flavours cycle so
every set of 4 consecutive cases holds one of each: plain random chains, current wrap (du near 0,
sustained drive of one sign), voltage saturation (dv = 0, strong drive, vth at its 17-bit
maximum), and dense spiking with biases (one du and dv for all layers, so `run_chain` takes its
skewed schedule). Over 15 cases the first layer's weight_exp runs through -7..7; sign modes
cycle over the layers.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from strl.export.loihi import (
    A_IN_LIMIT,
    BIAS_EXP_MAX,
    BIAS_EXP_MIN,
    BIAS_MANT_MAX,
    BIAS_MANT_MIN,
    DECAY_MAX,
    DU_NO_MEMORY,
    GRADED_LIMIT,
    VTH_MAX,
    WEIGHT_EXP_MAX,
    WEIGHT_EXP_MIN,
)
from strl.export.loihi.fixed_point import clip_weights, truncate_weights
from strl.files import atomic_write

__all__ = ["LayerSpec", "Case", "random_cases", "edge_cases", "save_cases", "load_cases", "main"]

LAYER_FIELDS = ("weights", "weight_exp", "num_weight_bits", "sign_mode", "du", "dv", "vth", "bias_mant", "bias_exp")
RESULT_FIELDS = ("u", "v", "s")
TIMING_FIELDS = ("lava_run_s", "lava_steady_s")  # set by `strl.export.loihi.lava.reference --timing`
_FLAVOURS = ("plain", "wrap", "saturate", "spiky")


@dataclass
class LayerSpec:
    """Raw Lava parameters of one Dense + LIF layer (sign_mode numbered as Lava's SignMode)."""

    weights: np.ndarray
    weight_exp: int
    num_weight_bits: int
    sign_mode: int
    du: int
    dv: int
    vth: int
    bias_mant: np.ndarray
    bias_exp: np.ndarray


@dataclass
class Case:
    """Input x (T, n_in), whether it is graded, the layers, and (once run) Lava's u, v, s."""

    x: np.ndarray
    graded: bool
    layers: list[LayerSpec]
    flavour: str = "plain"
    results: list[dict[str, np.ndarray]] = field(default_factory=list)
    lava_run_s: float = float("nan")  # wall seconds of Lava's run() (compile, start, steps), once run
    lava_steady_s: float = float("nan")  # wall seconds of steps 2..T alone (compile and start excluded)


def _held_magnitude(w: np.ndarray, sign_mode: int, num_weight_bits: int) -> np.ndarray:
    """|w| after Lava's clipping and truncation (floor shifts can grow a negative weight)."""
    return np.abs(truncate_weights(clip_weights(w, sign_mode), sign_mode, num_weight_bits))


def _fit_weights(w: np.ndarray, sign_mode: int, num_weight_bits: int, weight_exp: int, x_max: int) -> np.ndarray:
    """Shrink w until max_row sum |w| * x_max * 2^weight_exp <= 2^17 (no step can overflow)."""
    while _held_magnitude(w, sign_mode, num_weight_bits).sum(axis=1).max() * x_max * 2.0**weight_exp > A_IN_LIMIT:
        w = (w / 2).astype(np.int64)
    return w


def _layer(rng: np.random.Generator, n_in: int, n_out: int, sign_mode: int, weight_exp: int, flavour: str) -> LayerSpec:
    """Raw parameters for one layer fed by 0/1 spikes (`_fit_weights` keeps |a| <= A_IN_LIMIT)."""
    if flavour == "wrap":
        # one sign of drive, slow current decay: u integrates past 2^23 and wraps
        base = rng.integers(100, 300, (n_out, n_in)) * (-1 if sign_mode == 3 else 1)
        if sign_mode == 1:
            base *= rng.choice([-1, 1], size=(n_out, 1))
        du, dv, vth = (int(rng.integers(0, 3)), int(rng.integers(0, DECAY_MAX + 1)),
                       int(rng.integers(1 << 16, VTH_MAX + 1)))
    elif flavour == "saturate":
        base = rng.integers(-300, 300, (n_out, n_in))
        if sign_mode == 1:
            base = base - 150  # mostly negative drive: v runs into -(2^23 - 1)
        du, dv, vth = int(rng.choice([DU_NO_MEMORY, int(rng.integers(0, DECAY_MAX + 1))])), 0, VTH_MAX
    else:
        base = rng.integers(-300, 300, (n_out, n_in))
        du, dv = int(rng.integers(0, DECAY_MAX + 1)), int(rng.integers(0, DECAY_MAX + 1))
        vth = int(rng.integers(0, 64)) if flavour == "spiky" else int(rng.integers(0, 1 << 12))
    num_weight_bits = int(rng.choice([8, 8, 7, 5, 3, 1]))
    w = _fit_weights(base.astype(np.int64), sign_mode, num_weight_bits, weight_exp, 1)
    if flavour in ("spiky", "plain"):
        bias_mant = rng.integers(BIAS_MANT_MIN, BIAS_MANT_MAX + 1, n_out)  # the whole 13-bit range
    else:
        bias_mant = rng.integers(-64, 64, n_out)
    bias_exp = (np.zeros(n_out, dtype=np.int64) if flavour == "wrap"
                else rng.integers(BIAS_EXP_MIN, BIAS_EXP_MAX + 1, n_out))
    return LayerSpec(w, weight_exp, num_weight_bits, sign_mode, du, dv, vth, bias_mant, bias_exp)


def _input(rng: np.random.Generator, steps: int, layer: LayerSpec, graded: bool,
           flavour: str) -> tuple[np.ndarray, LayerSpec]:
    """Input for the first layer: 0/1 spikes, or graded payloads scaled to use the |a| budget."""
    n_in = layer.weights.shape[1]
    if not graded:
        rate = 0.8 if flavour in ("wrap", "saturate") else rng.uniform(0.1, 0.6)
        return (rng.random((steps, n_in)) < rate).astype(np.int64), layer
    rows = _held_magnitude(layer.weights, layer.sign_mode, layer.num_weight_bits).sum(axis=1).max()
    budget = A_IN_LIMIT / (max(int(rows), 1) * 2.0**layer.weight_exp)
    x_max = int(np.clip(budget * rng.uniform(0.3, 1.0), 1, GRADED_LIMIT // 2))
    x = rng.integers(-x_max, x_max + 1, (steps, n_in))
    if flavour == "wrap":
        x = np.abs(x)  # sustained drive of one sign
    layer.weights = _fit_weights(layer.weights, layer.sign_mode, layer.num_weight_bits, layer.weight_exp, x_max)
    return x.astype(np.int64), layer


def random_cases(seed: int = 0, n_cases: int = 24, min_steps: int = 200) -> list[Case]:
    """n_cases random chains of 2-3 layers, 200+ steps, covering the features listed above."""
    rng = np.random.default_rng(seed)
    cases = []
    for k in range(n_cases):
        flavour = _FLAVOURS[k % len(_FLAVOURS)]
        steps = int(rng.integers(min_steps, min_steps + 57))
        n_layers = int(rng.integers(2, 4))
        widths = [int(w) for w in rng.integers(2, 9, n_layers + 1)]
        graded = bool(k % 2 == 0 or flavour == "wrap")
        layers = []
        for i in range(n_layers):
            weight_exp = -7 + (k % 15) if i == 0 else int(rng.integers(-7, 8))
            sign_mode = 1 + (k + i) % 3
            layers.append(_layer(rng, widths[i], widths[i + 1], sign_mode, weight_exp, flavour))
        if flavour == "spiky":  # one du, dv for the whole chain: run_chain's skewed schedule
            for spec in layers[1:]:
                spec.du, spec.dv = layers[0].du, layers[0].dv
        x, layers[0] = _input(rng, steps, layers[0], graded, flavour)
        cases.append(Case(x=x, graded=graded, layers=layers, flavour=flavour))
    return cases


def edge_cases() -> list[Case]:
    """Hand-made cases at the edges of the ranges: synaptic input exactly +-2^17 (u = -2^23 wraps to
    +2^23, u = +2^23 is kept), positive saturation into a spike at vth = 2^17 - 1, vth = 0, extreme
    biases, weight_exp -8 and 7, and out-of-range raw weights in every sign mode."""
    def spec(w, du=DU_NO_MEMORY, dv=0, vth=VTH_MAX, weight_exp=0, sign_mode=1, bits=8, bias_mant=0, bias_exp=0):
        w = np.asarray(w, dtype=np.int64)
        n = w.shape[0]
        return LayerSpec(w, weight_exp, bits, sign_mode, du, dv, vth, np.broadcast_to(bias_mant, n).astype(np.int64),
                         np.broadcast_to(bias_exp, n).astype(np.int64))

    steps = 200
    limit = np.full((steps, 1), A_IN_LIMIT // 2)  # with weight +-2 this is a = +-2^17 every step
    out = []
    for du in (DU_NO_MEMORY, 0, 7):
        out.append(Case(x=limit, graded=True, flavour="edge",
                        layers=[spec([[2], [-2]], du=du), spec([[2, 2]], dv=2048, vth=10)]))
    out.append(Case(x=np.full((steps, 2), 1 << 15), graded=True, flavour="edge",  # v saturates at +(2^23 - 1), spikes
                    layers=[spec([[2, 2], [2, 0]], weight_exp=0, dv=0), spec([[255, -255]], sign_mode=1, vth=0)]))
    rng = np.random.default_rng(7)
    out.append(Case(x=(rng.random((steps, 3)) < 0.5).astype(np.int64), graded=False, flavour="edge",
                    layers=[spec([[300, -300, 1], [-7, 3, 255], [0, 0, 0]], vth=0, dv=DECAY_MAX,
                                 bias_mant=[BIAS_MANT_MIN, BIAS_MANT_MAX, 1], bias_exp=[BIAS_EXP_MAX, BIAS_EXP_MAX, 0],
                                 weight_exp=WEIGHT_EXP_MAX, bits=3),
                            spec([[300, -1, 9]], sign_mode=2, weight_exp=WEIGHT_EXP_MIN, vth=0, bits=5,
                                 bias_mant=3, bias_exp=2),
                            spec([[-300]], sign_mode=3, weight_exp=-3, du=100, dv=9, vth=1, bias_mant=64)]))
    return out


def save_cases(cases: list[Case], path: Path | str) -> None:
    """Write cases (and results, where present) to one compressed npz, atomically."""
    arrays: dict[str, np.ndarray] = {"n_cases": np.array(len(cases))}
    for k, case in enumerate(cases):
        arrays[f"c{k}/x"] = case.x.astype(np.int32)
        arrays[f"c{k}/graded"] = np.array(case.graded)
        arrays[f"c{k}/flavour"] = np.array(case.flavour)
        arrays[f"c{k}/n_layers"] = np.array(len(case.layers))
        for i, layer in enumerate(case.layers):
            for name in LAYER_FIELDS:
                arrays[f"c{k}/l{i}/{name}"] = np.asarray(getattr(layer, name), dtype=np.int32)
        for name in TIMING_FIELDS:
            if np.isfinite(getattr(case, name)):
                arrays[f"c{k}/{name}"] = np.array(getattr(case, name))
        for i, res in enumerate(case.results):
            arrays[f"c{k}/l{i}/u"] = res["u"].astype(np.int32)
            arrays[f"c{k}/l{i}/v"] = res["v"].astype(np.int32)
            arrays[f"c{k}/l{i}/s"] = res["s"].astype(np.uint8)
    atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))


def load_cases(path: Path | str) -> list[Case]:
    """Read cases written by `save_cases`; results come back when the file holds them."""
    with np.load(path) as data:
        cases = []
        for k in range(int(data["n_cases"])):
            layers, results = [], []
            for i in range(int(data[f"c{k}/n_layers"])):
                vals = {name: data[f"c{k}/l{i}/{name}"].astype(np.int64) for name in LAYER_FIELDS}
                scalars = {n: int(vals[n]) for n in LAYER_FIELDS if n not in ("weights", "bias_mant", "bias_exp")}
                layers.append(LayerSpec(weights=vals["weights"], bias_mant=vals["bias_mant"],
                                        bias_exp=vals["bias_exp"], **scalars))
                if f"c{k}/l{i}/u" in data:
                    results.append({r: data[f"c{k}/l{i}/{r}"].astype(np.int64) for r in RESULT_FIELDS})
            cases.append(Case(x=data[f"c{k}/x"].astype(np.int64), graded=bool(data[f"c{k}/graded"]), layers=layers,
                              flavour=str(data[f"c{k}/flavour"]), results=results,
                              **{name: float(data[f"c{k}/{name}"]) for name in TIMING_FIELDS
                                 if f"c{k}/{name}" in data}))
    return cases


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m strl.export.loihi.lava.cases", description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cases", type=int, default=24)
    parser.add_argument("--steps", type=int, default=200, help="minimum steps per case")
    parser.add_argument("-o", "--out", type=Path, required=True)
    args = parser.parse_args(argv)
    save_cases(random_cases(args.seed, args.cases, args.steps) + edge_cases(), args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
