"""The energy report: counts of a checkpoint over a split, priced per hardware profile, beside
the ANN baselines (the DT checkpoint when given, and always the same network as a dense ANN).

    joules_per_decision = joules_total / valid tokens ; joules_per_trajectory = joules_total / trajectories
The dense ANN is the same network with every synaptic op a MAC, one pass instead of T_s, a LIF
replaced by one activation per neuron; ANN baselines on a neuromorphic profile are priced on its
host (CMOS) profile, since an ANN's MACs cannot run on the chip.

`device` (`strl.device`: cpu, cuda, auto) is where the counting forward passes run; the counts
are exact integers, the same on every device (the hooks return Python numbers).

Each side carries its policy's measured quality (`policy`: held-out accuracy and closed-loop
success from its checkpoint), so joules are never read without what they buy; `literature`
holds the SNN papers' formula for the same counts (`strl.energy.literature`) beside the honest ones.
Pricing (`strl.energy.pricing`) is stated and the same on both sides: weight reads by `dataflow`
(`strl.energy.dataflow`: per-token reuse by default, per-op, none, or the profile's own price) from
the memory organisation (`memory`: one SRAM sized to the weights, banks, or PE-resident), and the
ANN zero-skipped (default) or dense. Counting and pricing are separate: `reprice` prices a saved
report's counts again under other assumptions, without the checkpoint.
Schema 2 (issue 14): per-token binary counting, `policy`, `literature`, `model.neuron`, `dataflow`.
Schema 3 (issue 26): `pricing`, zero-skip ANN counts (`ann.mac_nz`), `zero_skip_same_network`,
`checkpoint_dense`, the baseline's `parameters`/`model`/`same_architecture`, `breakeven`, `spike_budget`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from strl.checkpoint import Checkpoint, load_checkpoint
from strl.config import ModelConfig
from strl.device import model_device, move_batch, resolve_device
from strl.energy.breakeven import breakeven, spike_budget
from strl.energy.costs import CostProfile
from strl.energy.dataflow import DATAFLOWS
from strl.energy.hooks import OpCounts, count_ops
from strl.energy.literature import literature_energy
from strl.energy.pricing import Pricing, Side, memory_summary, price_ann, price_layers, price_model, qnn_bits, ratio
from strl.energy.schema import check_report
from strl.errors import ConfigError, DataError
from strl.families import family_of
from strl.partition import partition
from strl.sources import dataset_for
from strl.trajectories import Trajectories, iter_batches, model_inputs

__all__ = ["SCHEMA_VERSION", "EnergyReport", "measure", "build_report", "assemble", "reprice", "side_from_report",
           "model_label", "policy_summary"]

SCHEMA_VERSION = 3
HIDDEN_KINDS = ("container", "identity")  # pure containers: their children count themselves


@dataclass(frozen=True)
class EnergyReport:
    """Everything `strl-energy report` prints; JSON round-trips through to_dict/from_dict."""

    checkpoint: str
    kind: str
    model: dict[str, Any]
    split: str
    tokens: int
    trajectories: int
    t_steps: int
    layers: list[dict[str, Any]]
    totals: dict[str, Any]
    per_decision: dict[str, float]
    per_trajectory: dict[str, float]
    energy: dict[str, dict[str, Any]]
    ann_baseline: dict[str, Any]
    uncounted: list[dict[str, Any]]
    profiles: dict[str, dict[str, Any]]
    notes: list[str] = field(default_factory=list)
    dataset: dict[str, Any] = field(default_factory=dict)  # name, state_dim, split counted (absent in older reports)
    # label, held-out accuracy, closed-loop success of the checkpoint
    policy: dict[str, Any] = field(default_factory=dict)
    # name, and per profile where the weights live (energy.dataflow)
    dataflow: dict[str, Any] = field(default_factory=dict)
    # the SNN papers' formula on these counts (energy.literature)
    literature: dict[str, Any] = field(default_factory=dict)
    pricing: dict[str, Any] = field(default_factory=dict)  # energy.pricing.Pricing: dataflow, memory, ann
    # a spiking model's break-even against its strongest fair twin, per profile and dataflow (energy.breakeven)
    breakeven: dict[str, Any] = field(default_factory=dict)
    spike_budget: dict[str, Any] = field(default_factory=dict)  # spikes per synapse beside the literature's thresholds
    schema_version: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        if self.schema_version != SCHEMA_VERSION:
            raise DataError(f"energy report schema_version {self.schema_version!r} is not {SCHEMA_VERSION}")
        if self.tokens < 0 or self.trajectories < 0:
            raise DataError("tokens and trajectories must be >= 0")
        if self.kind not in ("strl", "dt"):
            raise DataError(f"kind must be 'strl' or 'dt', got {self.kind!r}")
        missing = set(self.energy) - set(self.profiles)
        if missing:
            raise DataError(f"energy priced on profiles {sorted(missing)} that the report does not define")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {"schema_version": d.pop("schema_version"), **d}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "EnergyReport":
        names = {f.name for f in fields(cls)}
        optional = ("notes", "dataset", "policy", "literature", "dataflow", "pricing", "breakeven", "spike_budget")
        unknown, missing = set(d) - names, {f.name for f in fields(cls) if f.name not in optional} - set(d)
        if unknown or missing:
            raise DataError(f"not an energy report (unknown keys {sorted(unknown)}, missing {sorted(missing)})")
        return cls(**d)


@torch.no_grad()  # not inference_mode: the hooks read tensor version counters
def measure(model: nn.Module, traj: Trajectories, norm, n_actions: int, batch_size: int = 64,
            progress: bool = False, desc: str = "counting") -> OpCounts:
    """Run the model over the trajectories with count_ops (batches moved to the model's device);
    return the counts. `progress`: a bar named `desc` (strl.progress: lines in a log)."""
    from strl.progress import bar

    model.eval()
    device = model_device(model)
    batches = bar(iter_batches(traj, norm, n_actions, batch_size), total=-(-len(traj) // batch_size), desc=desc,
                  unit="batch", enabled=progress)
    with count_ops(model) as counts:
        for b in batches:
            model(*model_inputs(move_batch(b, device)))
    return counts


def _model_summary(cfg) -> dict[str, Any]:
    keys = ("kind", "d_model", "n_layers", "n_heads", "d_hidden", "t_steps", "attention", "alpha", "theta", "neuron",
            "attention_scale", "prev_action_input", "variant", "act_bits", "weight_bits")
    return {k: getattr(cfg, k) for k in keys if hasattr(cfg, k)}


def model_label(cfg) -> str:
    """How a report names a model: its family's label (`strl.families`)."""
    return family_of(cfg).label


def policy_summary(ckpt: Checkpoint) -> dict[str, Any]:
    """The checkpoint's own measured quality (final evaluation, when it ran): accuracy and success."""
    m = ckpt.metrics
    test, closed = m.get("test") or {}, m.get("closed_loop") or {}
    return {"label": model_label(ckpt.model_config), "split": test.get("split", "test" if test else None),
            "accuracy": test.get("accuracy"), "closed_loop_success": closed.get("success_rate")}


def _counted(ckpt, traj, batch_size: int, progress: bool, device: torch.device,
             role: str = "model") -> tuple[OpCounts, dict[str, Any]]:
    counts = measure(ckpt.build_model(device), traj, ckpt.normalization, ckpt.model_config.n_actions,
                     batch_size, progress, f"counting {role} ({family_of(ckpt.model_config).name})")
    return counts, counts.totals()


def _per(totals: dict[str, Any], n: int) -> dict[str, float]:
    keys = ("ac", "mac", "mac_nnz", "adds", "nonlinear", "neuron_updates", "spikes", "dense")
    return {k: totals[k] / n for k in keys} if n else {}


def _n_params(ckpt: Checkpoint) -> int:
    """Every stored parameter of the model: the weight bytes its memory must hold."""
    return int(sum(t.numel() for t in ckpt.state_dict.values()))


def _architecture(cfg) -> tuple[str, str]:
    """What a twin must share with the model: the network's kind and its variant (its layers)."""
    return cfg.kind, cfg.variant


def _count_side(ckpt: Checkpoint, path: Path, traj: Trajectories, batch_size: int, progress: bool,
                device: torch.device, role: str = "model") -> tuple[Side, OpCounts]:
    """Count a checkpoint over trajectories: its Side (layers placed by the partition); `role`
    (model, baseline) names its progress bar."""
    counts, totals = _counted(ckpt, traj, batch_size, progress, device, role)
    cfg = ckpt.model_config
    place = partition(cfg)
    layers = [r.to_dict() | {"placement": place.get(r.name, "host")} for r in counts.layers.values()
              if r.kind not in HIDDEN_KINDS]
    extra = {"checkpoint": str(path), "kind": ckpt.kind, "model": _model_summary(cfg), "cfg": cfg,
             "policy": policy_summary(ckpt), "uncounted": list(counts.uncounted.values()),
             "graph": family_of(cfg).layers(cfg)}
    return Side(layers, totals, counts.tokens, counts.trajectories, _n_params(ckpt), family_of(cfg).spiking,
                extra), counts


def build_report(checkpoint: Path, split: str | None, profiles: dict[str, CostProfile], chosen: list[CostProfile],
                 baseline: Path | None = None, max_trajectories: int | None = None, batch_size: int = 64,
                 cache_dir: Path | None = None, progress: bool = False, device: str | torch.device = "cpu",
                 dataflow: str = "per-token", memory: str = "monolithic", ann_pricing: str = "zero-skip",
                 allow_other_twin: bool = False) -> EnergyReport:
    """Count the checkpoint (and the baseline) over a split of its own data (default: the
    held-out split, `strl.sources.dataset_for`) on `device` and price on the chosen profiles
    under the pricing (`strl.energy.pricing.Pricing`: dataflow, memory organisation, ANN pricing). A
    baseline of another architecture (the DT against STRL, one architecture's twin against
    another's) is refused in one line unless `allow_other_twin`, and then labelled."""
    pricing = Pricing(dataflow, memory, ann_pricing)
    dev = resolve_device(device)
    ckpt = load_checkpoint(checkpoint)
    base = load_checkpoint(baseline) if baseline is not None else None
    if base is not None:
        _check_twin(ckpt, base, allow_other_twin)
    data, split, traj = _split(ckpt, split, max_trajectories, cache_dir)
    side, _ = _count_side(ckpt, checkpoint, traj, batch_size, progress, dev)
    bside = None
    if base is not None:
        _, _, btraj = _split(base, split, max_trajectories, cache_dir)
        bside, _ = _count_side(base, baseline, btraj, batch_size, progress, dev, "baseline")
    return assemble(side, bside, profiles, chosen, pricing, data, split)


def _check_twin(ckpt: Checkpoint, base: Checkpoint, allow: bool) -> None:
    if family_of(base.model_config).spiking:
        raise ConfigError(f"the baseline is a spiking model ({model_label(base.model_config)}): give an ANN")
    mine, theirs = ckpt.dataset.get("name"), base.dataset.get("name")
    if mine != theirs or ckpt.model_config.state_dim != base.model_config.state_dim:
        raise ConfigError(f"the baseline was trained on other data ({theirs}, state_dim "
                          f"{base.model_config.state_dim}) than the model ({mine}, state_dim "
                          f"{ckpt.model_config.state_dim}): give an ANN trained on the model's data")
    a, b = _architecture(ckpt.model_config), _architecture(base.model_config)
    if a != b and not allow:
        raise ConfigError(f"the baseline's architecture ({'/'.join(b)}) differs from the model's ({'/'.join(a)}): "
                          "train its own twin (strl-train --model ann --variant "
                          f"{ckpt.model_config.variant}) or pass --allow-other-twin to compare anyway, labelled")


def assemble(side: Side, bside: Side | None, profiles: dict[str, CostProfile], chosen: list[CostProfile],
             pricing: Pricing, data: dict[str, Any], split: str) -> EnergyReport:
    """Price a counted model (and its baseline) into a report: its energy per profile, the ANN
    sides, the literature convention and, for a spiking model, the break-even."""
    layers = price_layers(side, chosen, profiles, pricing)
    energy = price_model(side, chosen, profiles, pricing)
    tokens, n_traj, totals = side.tokens, side.trajectories, side.totals
    ann = _ann_sides(side, bside, chosen, profiles, pricing, energy)
    literature = literature_energy(layers, int(totals["ann"]["mac"]), tokens, side.spiking)
    if bside is not None:
        blit = literature_energy([], int(bside.totals["ann"]["mac"]), bside.tokens, spiking=False)
        literature["baseline_joules_per_decision"] = blit["ann_joules_per_decision"]
        literature["model_over_baseline"] = ratio(literature["joules_per_decision"], blit["ann_joules_per_decision"])
    cfg, kind = side.extra["cfg"], side.extra["kind"]
    t_steps = cfg.t_steps if kind == "strl" else 1
    be, budget = (_breakeven(side, bside, chosen, profiles, pricing, t_steps) if side.spiking else ({}, {}))
    return EnergyReport(
        checkpoint=side.extra["checkpoint"], kind=kind, model=side.extra["model"], split=split,
        tokens=tokens, trajectories=n_traj, t_steps=t_steps,
        layers=layers, totals={k: v for k, v in totals.items() if k != "ann"} | {"ann_dense": totals["ann"]},
        per_decision=_per(totals, tokens), per_trajectory=_per(totals, n_traj), energy=energy, ann_baseline=ann,
        uncounted=side.extra["uncounted"], profiles=_used_profiles(chosen, profiles),
        notes=_notes(cfg, layers, ann, pricing), dataset=data, policy=side.extra["policy"], literature=literature,
        dataflow=memory_summary(chosen, profiles, side.n_params, pricing), pricing=pricing.to_dict(),
        breakeven=be, spike_budget=budget,
    )


def _ann_sides(side: Side, bside: Side | None, chosen: list[CostProfile], profiles: dict[str, CostProfile],
               pricing: Pricing, energy: dict[str, Any]) -> dict[str, Any]:
    """The ANN sides: the model's own network as a dense ANN; for a one-pass model also zero-skipped;
    the baseline checkpoint under the chosen ANN pricing, and dense beside it."""
    cfg = side.extra["cfg"]
    t = cfg.t_steps if side.extra["kind"] == "strl" else 1
    bits = qnn_bits(cfg)
    dense = price_ann(side.totals["ann"], chosen, profiles, side.tokens, side.trajectories, energy, side.n_params,
                      pricing, "dense", bits)
    dense["description"] = (f"the same {model_label(cfg)} network as a dense ANN, priced, not trained: every synaptic "
                            f"op a MAC, one pass instead of T_s = {t}, each LIF an activation")
    out: dict[str, Any] = {"dense_same_network": dense, "zero_skip_same_network": None, "checkpoint": None,
                           "checkpoint_dense": None}
    if not side.spiking:  # a one-pass ANN: its own zeros, counted from its tensors
        zs = price_ann(side.totals["ann"], chosen, profiles, side.tokens, side.trajectories, energy, side.n_params,
                       pricing, "zero-skip", bits)
        zs["description"] = f"this {model_label(cfg)} network, zero-skipped: no MAC and no weight row for a zero input"
        out["zero_skip_same_network"] = zs
    if bside is not None:
        out["checkpoint"] = _baseline_side(bside, side, chosen, profiles, pricing, pricing.ann, energy)
        if pricing.ann != "dense":
            out["checkpoint_dense"] = _baseline_side(bside, side, chosen, profiles, pricing, "dense", energy)
    return out


def _baseline_side(bside: Side, side: Side, chosen: list[CostProfile], profiles: dict[str, CostProfile],
                   pricing: Pricing, ann_pricing: str, energy: dict[str, Any]) -> dict[str, Any]:
    """The baseline checkpoint's counts priced as an ANN, with its own totals, quality, parameters
    and whether it was counted on the model's trajectories and shares its architecture."""
    bcfg, cfg = bside.extra["cfg"], side.extra["cfg"]
    out = price_ann(bside.totals["ann"], chosen, profiles, bside.tokens, bside.trajectories, energy, bside.n_params,
                    pricing, ann_pricing, qnn_bits(bcfg))
    same = _architecture(bcfg) == _architecture(cfg)
    how = "zero-skipped (no MAC and no weight row for a zero input)" if ann_pricing == "zero-skip" else \
        "dense (every synaptic op a MAC)"
    out.update(checkpoint=bside.extra["checkpoint"], kind=bside.extra["kind"], model=bside.extra["model"],
               tokens=bside.tokens, trajectories=bside.trajectories, parameters=bside.n_params,
               totals={k: v for k, v in bside.totals.items() if k != "ann"},
               uncounted=bside.extra["uncounted"], same_trajectories=bside.tokens == side.tokens,
               same_architecture=same,
               description=f"the {model_label(bcfg)} checkpoint, trained, priced as an ANN, {how}"
                           + ("" if same else f"; another architecture than the {model_label(cfg)}'s (labelled)"),
               policy=bside.extra["policy"])
    return out


def _fair_twins(ann: dict[str, Any], chosen: list[CostProfile]) -> dict[str, tuple[str, float]]:
    """Per profile the strongest fair ANN side of a report: the cheapest of the same-architecture
    baseline (either pricing) and the model's own network as a dense ANN."""
    sides = [("dense_same_network", ann["dense_same_network"])]
    base = ann.get("checkpoint")
    if base and base.get("same_architecture"):
        sides += [(f"baseline ({base['pricing']})", base), ("baseline (dense)", ann.get("checkpoint_dense"))]
    out = {}
    for p in chosen:
        priced = [(n, s["energy"][p.name]["joules_per_decision"]) for n, s in sides if s]
        priced = [x for x in priced if x[1]]
        if priced:
            out[p.name] = min(priced, key=lambda x: x[1])
    return out


def _breakeven(side: Side, bside: Side | None, chosen: list[CostProfile], profiles: dict[str, CostProfile],
               pricing: Pricing, t_steps: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """breakeven[profile][dataflow] (energy.breakeven) against the strongest fair twin priced under
    the same dataflow and memory, and the spike budget beside the literature's thresholds."""
    twins = {}
    for df in DATAFLOWS:
        if df == "profile":
            continue
        priced = replace(pricing, dataflow=df)
        energy = price_model(side, chosen, profiles, priced)
        twins[df] = _fair_twins(_ann_sides(side, bside, chosen, profiles, priced, energy), chosen)
    return breakeven(side, chosen, profiles, pricing, twins, t_steps), spike_budget(side)


def _split(ckpt: Checkpoint, split: str | None, max_trajectories: int | None,
           cache_dir: Path | None) -> tuple[dict[str, Any], str, Trajectories]:
    """The checkpoint's own data: a summary, the split's name and its (first N) trajectories."""
    if max_trajectories is not None and max_trajectories < 1:
        raise ConfigError(f"--max-trajectories must be >= 1, got {max_trajectories}")
    ds = dataset_for(ckpt, cache_dir)
    split = split or ds.held_out
    traj = ds.split(split)
    if max_trajectories is not None:
        traj = traj.subset(np.arange(min(max_trajectories, len(traj))))
    return ({"name": ds.name, "state_dim": ds.state_dim, "split": split, "split_trajectories": len(ds.split(split))},
            split, traj)


def _used_profiles(chosen: list[CostProfile], profiles: dict[str, CostProfile]) -> dict[str, dict[str, Any]]:
    """The chosen profiles and the hosts they price host work on, as the report stores them."""
    used = {p.name: p for p in chosen}
    for p in chosen:
        if p.host:
            used[p.host] = profiles[p.host]
    return {n: p.to_dict() for n, p in used.items()}


def _notes(cfg, layers: list[dict[str, Any]], ann: dict[str, Any], pricing: Pricing) -> list[str]:
    notes = [f"priced with the {pricing.dataflow} dataflow, {pricing.memory} weight memory and {pricing.ann} ANN "
             "pricing (energy.pricing)"]
    if ann["checkpoint"] and not ann["checkpoint"]["same_trajectories"]:
        notes.append("the baseline was counted on other trajectories (its checkpoint names another dataset): "
                     "compare per decision only")
    if ann["checkpoint"] and not ann["checkpoint"]["same_architecture"]:
        notes.append(f"the baseline is another architecture ({ann['checkpoint']['description']}): "
                     "its ratio compares architectures as well as neurons")
    mac_layers = [la["name"] for la in layers if la["kind"] == "linear" and la["mac"] > 0]
    fam = family_of(cfg)
    if fam.spiking and mac_layers:
        notes.append(f"{len(mac_layers)} Linear layers of the spiking model see real-valued inputs and run as MACs "
                     f"({fam.mac_inputs}): {', '.join(mac_layers)}")
    for name, key in (("dense ANN", "dense_same_network"), ("baseline", "checkpoint")):
        side = ann[key]
        if not side:
            continue
        for prof, e in side["energy"].items():
            r = e["model_over_ann"]
            if r is not None and r > 1:
                notes.append(f"on {prof} this model costs {r:.2f}x the {name} per decision")
    return notes


def _legacy_ann(layers: list[dict[str, Any]], ann: dict[str, Any]) -> dict[str, Any]:
    """A schema-2 report's ANN counts with the zero-skip ones derived from its layers: in a one-pass
    model every non-zero input of a synaptic layer was counted as an AC (a binary token) or in
    `mac_nnz` (a real one), so ac + mac_nnz is its zero-skipped MAC count (energy.hooks)."""
    if "mac_nz" in ann:
        return ann
    kinds = ("linear", "embedding", "attention")
    nz = sum(la["ac"] + la["mac_nnz"] for la in layers if la["kind"] in kinds)
    att = sum(la["ac"] + la["mac_nnz"] for la in layers if la["kind"] == "attention")
    return {**ann, "mac_nz": nz, "mac_nz_attention": att}


def side_from_report(d: dict[str, Any], label: str = "energy report") -> Side:
    """The counted side a saved report (schema 2 or 3) holds, to price again; checked against the
    report's schema first (strl.energy.schema.COUNTED), so a hand-edited one is one line naming
    `label` and the field."""
    check_report(d, label, counted=True)
    try:
        cfg = ModelConfig(**d["model"])
    except (TypeError, ValueError) as exc:  # a field ModelConfig does not know, or refuses
        raise DataError(f"{label}: model: not a model's config ({type(exc).__name__}: {str(exc)[:120]})") from None
    try:
        layers = [{k: v for k, v in la.items() if k != "energy_joules"} for la in d["layers"]]
        totals = {k: v for k, v in d["totals"].items() if k != "ann_dense"}
        spiking = family_of(cfg).spiking
        ann = d["totals"]["ann_dense"] if spiking else _legacy_ann(layers, d["totals"]["ann_dense"])
        totals["ann"] = {**ann, "mac_nz": ann.get("mac_nz", ann["mac"]),
                         "mac_nz_attention": ann.get("mac_nz_attention", ann["mac_attention"])}
        extra = {"checkpoint": d["checkpoint"], "kind": d["kind"], "model": d["model"], "cfg": cfg,
                 "policy": d.get("policy", {}), "uncounted": d["uncounted"], "graph": family_of(cfg).layers(cfg)}
        return Side(layers, totals, int(d["tokens"]), int(d["trajectories"]), int(d["dataflow"]["parameters"]),
                    spiking, extra)
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"{label}: not an energy report with its counts ({type(exc).__name__}: {exc})") from None


def _baseline_from_report(d: dict[str, Any], label: str = "energy report") -> Side | None:
    """The counted baseline a report holds (`ann_baseline.checkpoint`), or None; `d` is schema-checked
    (`side_from_report`), which types the fields read here."""
    b = (d.get("ann_baseline") or {}).get("checkpoint")
    if not b:
        return None
    if "parameters" not in b or "model" not in b:
        raise DataError("a schema-2 report's baseline holds no parameter count or model: count it again "
                        "(strl-energy report --baseline), or reprice the baseline's own report")
    try:
        cfg = ModelConfig(**b["model"])
    except (TypeError, ValueError) as exc:  # a field ModelConfig does not know, or refuses
        raise DataError(f"{label}: ann_baseline.checkpoint.model: not a model's config "
                        f"({type(exc).__name__}: {str(exc)[:120]})") from None
    ann = {**b["counts"], "mac": b["counts"].get("mac_dense", b["counts"]["mac"])}
    totals = {**b["totals"], "ann": ann}
    extra = {"checkpoint": b["checkpoint"], "kind": b["kind"], "model": b["model"], "cfg": cfg,
             "policy": b.get("policy", {}), "uncounted": b.get("uncounted", [])}
    return Side([], totals, int(b["tokens"]), int(b["trajectories"]), int(b["parameters"]), False, extra)


def reprice(d: dict[str, Any], profiles: dict[str, CostProfile], chosen: list[CostProfile],
            pricing: Pricing, label: str = "energy report") -> EnergyReport:
    """A saved report's counts priced again under `pricing` on the chosen profiles (no checkpoint,
    no data: the counts are exact and stored); a report its schema refuses is one line naming
    `label` (the file) and the field."""
    side, bside = side_from_report(d, label), _baseline_from_report(d, label)
    data = d.get("dataset", {})
    return assemble(side, bside, profiles, chosen, pricing, data, d["split"])
