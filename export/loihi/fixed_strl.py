"""Any spiking family in fixed point against its float model: `compare`, `--to fixed-point`.

Each family's quantiser and fixed-point forward pass are its entry in
`strl.export.loihi.families.FIXED_POINT` (the paper's STRL: `strl.export.loihi.quantize`,
`strl.export.loihi.fixed_paper.FixedPointSTRL`, re-exported here). `fixed_point_model(model, quantized)`
builds the pass of the model's family; `compare(...)` runs the float model and the fixed-point one
on the same batches and returns the per-layer spike agreement, the action agreement and both
accuracies over valid tokens; `export_fixed_point` writes a family's integers (and with verify the
agreement on a split of the checkpoint's data).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import torch
from torch import Tensor, nn

from strl.errors import ConfigError
from strl.export.loihi.families import FixedPointFamily, fixed_point_family
from strl.export.loihi.fixed_paper import FixedPointSTRL
from strl.export.loihi.fixed_point import Backend, resolve_backend
from strl.lif import LIF
from strl.sources import dataset_for
from strl.terminal import wrap_lines
from strl.trajectories import iter_batches

__all__ = ["FixedPointSTRL", "AgreementReport", "FixedPointFamily", "fixed_point_family", "fixed_point_model",
           "compare", "export_fixed_point", "render_table", "verify_batches"]


@dataclass
class AgreementReport:
    """Fixed point against float over valid tokens: spikes per layer, actions, accuracy."""

    layers: dict[str, dict[str, float]] = field(default_factory=dict)  # lif -> agreement, rates
    tokens: int = 0
    action_agreement: float = 0.0
    float_accuracy: float = 0.0
    fixed_accuracy: float = 0.0
    graded_clipped: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {"schema_version": 1, "tokens": self.tokens, "action_agreement": self.action_agreement,
                "float_accuracy": self.float_accuracy, "fixed_accuracy": self.fixed_accuracy,
                "graded_clipped": self.graded_clipped, "layers": self.layers}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "AgreementReport":
        if d.get("schema_version") != 1:
            raise ValueError(f"unsupported agreement report schema {d.get('schema_version')!r}")
        return cls(layers=d["layers"], tokens=d["tokens"], action_agreement=d["action_agreement"],
                   float_accuracy=d["float_accuracy"], fixed_accuracy=d["fixed_accuracy"],
                   graded_clipped=d["graded_clipped"])

    @property
    def min_spike_agreement(self) -> float:
        return min(row["spike_agreement"] for row in self.layers.values())


def fixed_point_model(model: nn.Module, quantized: Any, *, backend: Backend = "auto") -> Any:
    """The fixed-point forward pass of a quantised model, by its family (`strl.export.loihi.families.FIXED_POINT`)."""
    return fixed_point_family(model.cfg).model(model, quantized, backend=backend)


@torch.no_grad()
def compare(model: nn.Module, quantized: Any, batches: Iterable[dict[str, Tensor]], *,
            backend: Backend = "auto") -> AgreementReport:
    """Run float and fixed-point models on the batches (dicts as `strl.trajectories.iter_batches` yields)."""
    fixed = fixed_point_model(model, quantized, backend=backend)
    float_spikes: dict[str, Tensor] = {}
    hooks = [mod.register_forward_hook(lambda _m, _i, out, name=name: float_spikes.__setitem__(name, out))
             for name, mod in model.named_modules() if isinstance(mod, LIF)]
    equal: dict[str, float] = {}
    count: dict[str, float] = {}
    rate_f: dict[str, float] = {}
    rate_q: dict[str, float] = {}
    same = correct_f = correct_q = tokens = clipped = 0
    try:
        for b in batches:
            args = (b["states"], b["prev_actions"], b["rtg"], b["timesteps"], b["mask"])
            logits_f = model(*args)
            # the fixed-point pass runs the model's forward too: its float LIFs fire these hooks
            ref = dict(float_spikes)
            logits_q = fixed(*args)
            valid = b["mask"]  # (B, S)
            for name, sq in fixed.spikes.items():
                sf = ref[name]
                sel = valid[None, :, :, None].expand_as(sf)
                equal[name] = equal.get(name, 0.0) + float((sf == sq)[sel].sum())
                count[name] = count.get(name, 0.0) + float(sel.sum())
                rate_f[name] = rate_f.get(name, 0.0) + float(sf[sel].sum())
                rate_q[name] = rate_q.get(name, 0.0) + float(sq[sel].sum())
            pf, pq, act = logits_f.argmax(-1), logits_q.argmax(-1), b["actions"]
            same += int((pf == pq)[valid].sum())
            correct_f += int((pf == act)[valid].sum())
            correct_q += int((pq == act)[valid].sum())
            tokens += int(valid.sum())
            clipped += sum(fixed.clipped.values())
    finally:
        for h in hooks:
            h.remove()
    n = max(tokens, 1)
    layers = {name: {"spike_agreement": equal[name] / count[name], "float_rate": rate_f[name] / count[name],
                     "fixed_rate": rate_q[name] / count[name]} for name in equal}
    return AgreementReport(layers, tokens, same / n, correct_f / n, correct_q / n, clipped)


def verify_batches(ckpt: Any, split: str | None = None, limit: int | None = None, batch_size: int = 64,
                   cache_dir: Path | None = None, progress: str | None = None,
                   ) -> tuple[str, str, Iterator[dict[str, Tensor]]]:
    """(dataset name, split, batches) of a split of the checkpoint's own data (default: its
    held-out split), at most `limit` trajectories (`strl.sources.dataset_for`); `progress`: the
    name of a bar over the batches (strl.progress), or None."""
    from strl.progress import bar

    ds = dataset_for(ckpt, cache_dir)
    split = split or ds.held_out
    traj = ds.split(split)
    n = len(traj) if limit is None else min(limit, len(traj))
    batches = iter_batches(traj, ckpt.normalization, ckpt.model_config.n_actions, batch_size, limit=limit)
    return ds.name, split, bar(batches, total=-(-n // batch_size), desc=progress or "", unit="batch",
                               enabled=progress is not None)


def export_fixed_point(ckpt: Any, out_dir: Path, *, force: bool = False, verify: bool = False, split: str | None = None,
                       limit: int | None = None, batch_size: int = 64, cache_dir: Path | None = None,
                       backend: Backend = "auto", progress: bool = False) -> dict[str, Any]:
    """Quantise a spiking checkpoint, write out_dir/fixed_point.{npz,json}; with verify also run
    fixed point against float on `split` and write out_dir/verify.json (`progress`: a bar over
    its batches). Returns the summary."""
    from strl.export.output import OutputError, atomic_output, check_targets
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputError(f"{out_dir}: exists and is not a folder (--to fixed-point writes a folder)")
    if limit is not None and limit < 1 or batch_size < 1:
        raise ConfigError("--limit and --batch-size must be >= 1")
    resolve_backend(backend)  # refuse a bad backend before anything is written
    check_targets([out_dir / "fixed_point.npz", out_dir / "fixed_point.json"]
                  + ([out_dir / "verify.json"] if verify else []), force)
    model = ckpt.build_model()
    quantized = fixed_point_family(model.cfg).quantize(model)
    files = quantized.save(out_dir, force=force)
    summary: dict[str, Any] = {"folder": str(out_dir), "files": [str(f) for f in files],
                               "layers": quantized.report_rows()}
    if verify:
        name, split, batches = verify_batches(ckpt, split, limit, batch_size, cache_dir,
                                              "verify fixed point" if progress else None)
        report = compare(model, quantized, batches, backend=backend)
        summary["verify"] = {"dataset": name, "split": split, **report.to_dict()}
        with atomic_output(out_dir / "verify.json", force) as tmp:
            tmp.write_text(json.dumps(summary["verify"], indent=2) + "\n")
        summary["files"].append(str(out_dir / "verify.json"))
    return summary


def render_table(summary: dict[str, Any]) -> str:
    """The per-layer quantisation and (with --verify) agreement table of `export_fixed_point`."""
    verify = summary.get("verify", {}).get("layers", {})
    kw = max([4] + [len(row["kind"]) for row in summary["layers"]])  # room for longer kinds ("stream-dense")
    head = (f"{'layer':22} {'kind':{kw}} {'vth':>6} {'w_exp':>5} {'w rel err':>9} {'spike agr':>9} "
            f"{'rate f':>7} {'rate q':>7}")
    lines = [head, "-" * len(head)]
    for row in summary["layers"]:
        v = verify.get(row["layer"], {})
        err = f"{row['weight_rel_rms_error']:.2e}" if "weight_rel_rms_error" in row else "-"
        keys = ("spike_agreement", "float_rate", "fixed_rate")
        cells = [f"{v[k]:.5f}" if k == "spike_agreement" else f"{v[k]:.4f}" for k in keys] if v else ["-"] * 3
        lines.append(f"{row['layer']:22} {row['kind']:{kw}} {row['vth']:>6} {row['weight_exp']:>5} {err:>9} "
                     f"{cells[0]:>9} {cells[1]:>7} {cells[2]:>7}")
    notes = []
    if "verify" in summary:
        r = summary["verify"]
        notes += [f"{r['split']} split, {r['tokens']} tokens: action agreement {r['action_agreement']:.4f}; "
                  f"accuracy float {r['float_accuracy']:.4f}, fixed point {r['fixed_accuracy']:.4f}; "
                  f"graded inputs clipped {r['graded_clipped']}"]
    notes.append("wrote " + ", ".join(summary["files"]))
    for note in notes:  # the sentences wrap at the terminal's width (strl.terminal), the table above is narrower
        lines += ["", *wrap_lines([note])]
    return "\n".join(lines)
