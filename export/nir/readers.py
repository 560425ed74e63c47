"""Foreign NIR readers, run on our exported segments: `strl-export --to nir --verify-with R1,R2`.

Each segment file of `strl.export.nir.writer` is imported with each named reader (snnTorch's
`import_from_nir`, Norse's `from_nir`, nirtorch's generic interpreter, Sinabs', Rockpool's and
Spyx's `from_nir`), fed the host-boundary
input that our own float model gives it (the reference runner's values, which equal the model's:
tests/test_export_nir.py), stepped over the T_s micro-steps, and its spike trains compared with
ours, LIF node by LIF node. So each segment is judged on its own: a reader's error in one
segment never hides or causes another's. The whole graph is tried too, under a time limit
(nirtorch 2.6, under snnTorch, loops forever on a graph with two or more Output nodes): a graph
a reader cannot build is reported with a one-line reason, never a hang.
"""

from __future__ import annotations

import importlib.metadata
import signal
import threading
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from strl.errors import StrlError
from strl.export.nir.run import HostRunner, reference_segment_runner, run_partitioned
from strl.export.nir.writer import DT_S, ExportedGraph, Segment, graph_segments

__all__ = ["READERS", "Reader", "ReaderTimeout", "parse_readers", "verify_with", "held_out_batch", "export_verified",
           "IMPORT_TIMEOUT_S"]

IMPORT_TIMEOUT_S = 20.0  # a reader's import of one graph; nirtorch's importer never returns on some


class ReaderTimeout(StrlError, TimeoutError):
    """A foreign importer that did not return within the limit."""


@contextmanager
def _quiet() -> Iterator[None]:
    """Keep a foreign reader's prints (snnTorch prints its weight scaling) and log lines off our
    stdout, which carries the summary (JSON with --format json)."""
    import io
    import logging
    from contextlib import redirect_stdout

    previous = logging.root.manager.disable
    logging.disable(logging.WARNING)
    try:
        with redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logging.disable(previous)


@contextmanager
def _time_limit(seconds: float, what: str) -> Iterator[None]:
    """Raise ReaderTimeout in the main thread after `seconds` (SIGALRM; no limit elsewhere)."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "setitimer"):
        yield
        return

    def fire(signum: int, frame: Any) -> None:
        raise ReaderTimeout(f"{what} did not return within {seconds:g} s")

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


Stepper = Callable[[Tensor], tuple[Tensor, dict[str, Tensor]]]  # x (T, ..., n) -> (output, spikes per LIF node)


def _hooked(net: torch.nn.Module, nodes: tuple[str, ...], lifs: set[str]) -> dict[str, list[Tensor]]:
    seen: dict[str, list[Tensor]] = {n: [] for n in nodes if n in lifs}
    for n in seen:
        getattr(net, n.replace(".", "_")).register_forward_hook(
            lambda m, i, o, n=n: seen[n].append(o[0] if isinstance(o, tuple) else o))
    return seen


def _snntorch(graph: Any, segment: Segment, lifs: set[str]) -> Stepper:
    from snntorch.import_nir import import_from_nir

    net = import_from_nir(graph)

    def step(x: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        seen = _hooked(net, segment.nodes, lifs)
        out = torch.stack([net(x_t)[0] for x_t in x])
        return out, {n: torch.stack(v) for n, v in seen.items()}

    return step


def _stateful(net: torch.nn.Module, segment: Segment, lifs: set[str]) -> Stepper:
    """A module called as net(x_t, state) -> (y, state), as Norse's and nirtorch's graphs are."""

    def step(x: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        seen = _hooked(net, segment.nodes, lifs)
        outs, state = [], None
        for x_t in x:
            y, state = net(x_t, state)
            outs.append(y)
        return torch.stack(outs), {n: torch.stack(v) for n, v in seen.items()}

    return step


def _norse(graph: Any, segment: Segment, lifs: set[str]) -> Stepper:
    import norse.torch as norse_torch

    with warnings.catch_warnings():  # Norse announces each node it maps
        warnings.simplefilter("ignore")
        net = norse_torch.from_nir(graph, dt=DT_S)  # Norse's default dt (1e-3) is not the graph's
    return _stateful(net, segment, lifs)


def _nirtorch(graph: Any, segment: Segment, lifs: set[str]) -> Stepper:
    """nirtorch's generic interpreter with its default node map and a LIF of our own written from
    the NIR equations (nirtorch maps no neuron itself): it checks nirtorch's Affine and Linear."""
    import nir
    import nirtorch

    class _LIF(torch.nn.Module):
        def __init__(self, node: Any) -> None:
            super().__init__()
            self.node = node

        def forward(self, x: Tensor, state: Tensor | None = None) -> tuple[Tensor, Tensor]:
            nd = self.node
            tau, r = torch.from_numpy(nd.tau).float(), torch.from_numpy(nd.r).float()
            v = torch.zeros_like(x) if state is None else state
            v = v + DT_S / tau * (torch.from_numpy(nd.v_leak).float() - v + r * x)
            s = (v > torch.from_numpy(nd.v_threshold).float()).to(x.dtype)
            return s, torch.where(s > 0, torch.from_numpy(nd.v_reset).float(), v)

    net = nirtorch.nir_to_torch(graph, {nir.LIF: _LIF})
    return _stateful(net, segment, lifs)


def _sinabs(graph: Any, segment: Segment, lifs: set[str]) -> Stepper:
    """Sinabs 3.1.3's `from_nir` (nirtorch's deprecated GraphExecutor). Its layers are "Squeeze"
    layers over (batch x time, n); built with num_timesteps=1 they keep their state between
    calls, so one call is one micro-step."""
    from sinabs.nir import from_nir

    with warnings.catch_warnings():  # nirtorch.load's DeprecationWarning
        warnings.simplefilter("ignore")
        net = from_nir(graph, num_timesteps=1)

    def step(x: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        seen = _hooked(net, segment.nodes, lifs)
        lead, n = x.shape[1:-1], x.shape[-1]
        outs = [net(x_t.reshape(-1, n))[0] for x_t in x]
        spikes = {k: torch.stack(v).reshape(x.shape[0], *lead, -1) for k, v in seen.items()}
        return torch.stack(outs).reshape(x.shape[0], *lead, -1), spikes

    return step


def _rockpool(graph: Any, segment: Segment, lifs: set[str]) -> Stepper:
    """Rockpool 3.1.0's `from_nir` (torch backend): its modules take (batch, time, n) at once."""
    from rockpool.nn.modules.torch.nir import from_nir

    with warnings.catch_warnings():  # nirtorch.load's DeprecationWarning
        warnings.simplefilter("ignore")
        net = from_nir(graph)

    def step(x: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        seen = _hooked(net, segment.nodes, lifs)
        t, lead, n = x.shape[0], x.shape[1:-1], x.shape[-1]
        y = net(x.reshape(t, -1, n).transpose(0, 1))[0]  # (batch, time, n)

        def back(v: Tensor) -> Tensor:
            return v.transpose(0, 1).reshape(t, *lead, -1)

        return back(y), {k: back(v[0]) for k, v in seen.items()}

    return step


def _spyx(graph: Any, segment: Segment, lifs: set[str]) -> Stepper:
    """Spyx 1.0.0 (JAX, flax nnx): `from_nir` builds a Sequential of the chain from "input" to
    "output"; we step its layers ourselves to record each LIF's spikes. A node Spyx builds no
    layer for would shift that record, so a graph whose layer count differs is refused."""
    import jax.numpy as jnp
    import nir
    import numpy as np
    from spyx.nir import from_nir

    chain, node = [], "input"
    nxt = dict(graph.edges)
    while node in nxt and nxt[node] != "output":
        node = nxt[node]
        chain.append(node)
    n_in = int(np.prod(graph.nodes["input"].input_type["input"]))
    model, _ = from_nir(graph, jnp.zeros((1, 1, n_in), dtype=jnp.float32), dt=DT_S)
    built = (nir.Affine, nir.Linear, nir.LIF, nir.IF, nir.CubaLIF)
    kept = [c for c in chain if isinstance(graph.nodes[c], built)]
    if len(kept) != len(chain) or len(model.layers) != len(kept):
        dropped = [c for c in chain if c not in kept]
        raise StrlError(f"Spyx built {len(model.layers)} layers for {len(chain)} nodes (no layer for "
                        f"{', '.join(dropped) or '?'})")

    def step(x: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        t, lead, n = x.shape[0], x.shape[1:-1], x.shape[-1]
        xs = jnp.asarray(x.reshape(t, -1, n).numpy())
        state = model.initial_state(xs.shape[1])
        outs, seen = [], {k: [] for k in kept if k in lifs}
        for x_t in xs:
            h, new = x_t, []
            for key, layer, s in zip(kept, model.layers, state, strict=True):
                if s is None:
                    h = layer(h)
                else:
                    h, s = layer(h, s)
                new.append(s)
                if key in seen:
                    seen[key].append(torch.from_numpy(np.asarray(h)).reshape(*lead, -1))
            state = new
            outs.append(torch.from_numpy(np.asarray(h)).reshape(*lead, -1))
        return torch.stack(outs), {k: torch.stack(v) for k, v in seen.items()}

    return step


@dataclass(frozen=True)
class Reader:
    """A foreign NIR reader: its PyPI distribution and how to build a stepper from a NIR graph."""

    distribution: str
    build: Callable[[Any, Segment, set[str]], Stepper]

    def version(self) -> str | None:
        try:
            return importlib.metadata.version(self.distribution)
        except importlib.metadata.PackageNotFoundError:
            return None


READERS: dict[str, Reader] = {
    "snntorch": Reader("snntorch", _snntorch),
    "norse": Reader("norse", _norse),
    "nirtorch": Reader("nirtorch", _nirtorch),
    "sinabs": Reader("sinabs", _sinabs),
    "rockpool": Reader("rockpool", _rockpool),
    "spyx": Reader("spyx", _spyx),
}


def parse_readers(spec: str) -> list[str]:
    """'snntorch,norse' -> the names, refusing an unknown or uninstalled reader in one line."""
    names = [s.strip() for s in spec.split(",") if s.strip()]
    if not names:
        raise StrlError("--verify-with needs at least one reader")
    for n in names:
        if n not in READERS:
            raise StrlError(f"unknown NIR reader {n!r}; choose from {', '.join(READERS)}")
        if READERS[n].version() is None:
            raise StrlError(f"NIR reader {n!r} is not installed (pip install {READERS[n].distribution})")
    return names


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".strip()


def _whole_graph(reader: Reader, exported: ExportedGraph, timeout: float) -> str:
    """Whether the reader builds the whole graph (host boundaries and all), in one line."""
    whole = Segment("graph", tuple(n for n in exported.graph.nodes), (), (), exported.graph)
    try:
        with _quiet(), _time_limit(timeout, f"{reader.distribution}'s importer on the whole graph"):
            reader.build(exported.graph, whole, set())
    except Exception as exc:  # noqa: BLE001 - a foreign importer may raise anything: reported, not raised
        return f"refused: {_first_line(exc)}"
    return "imports (not run: its host boundaries need the host ops)"


@torch.no_grad()
def verify_with(exported: ExportedGraph, model: torch.nn.Module, batch: dict[str, Tensor], seg_dir: Path,
                readers: list[str], timeout: float = IMPORT_TIMEOUT_S) -> dict[str, Any]:
    """Per reader and segment: imported, ran, the lowest spike agreement of its LIF nodes with ours,
    the spike entries compared and how many differ (flips), exact (every spike train and the
    segment's output equal ours); per reader the totals, the flip rate and the whole graph's verdict.
    A flip rate, not only exact/not exact, because exactness is a matter of sample size where a
    reader rounds differently: Norse is exact at alpha = 0.5 (dyadic arithmetic) but not in general
    (alpha = 0.73: 3 flips in 49 M spike entries, 10 of 12 segments exact on 300 trajectories)."""
    import nir

    ours: dict[str, Tensor] = {}
    _, values = run_partitioned(exported, batch, HostRunner(model), lambda seg,
                                x: reference_segment_runner(seg, x, ours))
    lifs = set(ours)
    segments = graph_segments(exported)
    out: dict[str, Any] = {}
    for name in readers:
        reader = READERS[name]
        rows: dict[str, dict[str, Any]] = {}
        for seg in segments:
            x = values[seg.sources[0]]
            for s in seg.sources[1:]:
                x = x + values[s]
            row: dict[str, Any] = {"imported": False, "ran": False, "spike_agreement": None, "spike_entries": 0,
                                   "spike_flips": 0, "output_max_abs_diff": None, "exact": False, "error": None}
            try:
                with _quiet(), _time_limit(timeout, f"{name}'s importer on {seg.name}"):
                    step = reader.build(nir.read(seg_dir / f"{seg.name}.nir"), seg, lifs)
                row["imported"] = True
                with _quiet():
                    y, spikes = step(x)
                row["ran"] = True
                agree = [float((spikes[n] == ours[n]).float().mean()) for n in seg.nodes if n in lifs]
                row["spike_agreement"] = min(agree) if agree else None  # None: a segment without neurons (the head)
                row["spike_entries"] = sum(int(ours[n].numel()) for n in seg.nodes if n in lifs)
                row["spike_flips"] = sum(int((spikes[n] != ours[n]).sum()) for n in seg.nodes if n in lifs)
                ref = values[seg.nodes[-1]]
                if y.shape == ref.shape:
                    row["output_max_abs_diff"] = float((y.to(ref.dtype) - ref).abs().max())
                row["exact"] = (all(torch.equal(spikes[n], ours[n]) for n in seg.nodes if n in lifs)
                                and y.shape == ref.shape and torch.equal(y.to(ref.dtype), ref))
            except Exception as exc:  # noqa: BLE001 - reported per segment
                row["error"] = _first_line(exc)
            rows[seg.name] = row
        entries = sum(r["spike_entries"] for r in rows.values())
        flips = sum(r["spike_flips"] for r in rows.values())
        out[name] = {"version": reader.version(), "segments": rows, "segments_total": len(rows),
                     "imported": sum(r["imported"] for r in rows.values()), "ran": sum(r["ran"] for r in rows.values()),
                     "exact": sum(r["exact"] for r in rows.values()), "spike_entries": entries, "spike_flips": flips,
                     "flip_rate": flips / entries if entries else None,
                     "whole_graph": _whole_graph(reader, exported, timeout)}
    return out


def held_out_batch(ckpt: Any, limit: int, cache_dir: Path | None = None, split: str | None = None) -> dict[str, Tensor]:
    """The first `limit` trajectories of the checkpoint's held-out split (or `split`), trimmed to the longest."""
    import numpy as np

    from strl.sources import dataset_for
    from strl.trajectories import to_batch

    ds = dataset_for(ckpt, cache_dir)
    traj = ds.split(split or ds.held_out)
    b = to_batch(traj.subset(np.arange(min(limit, len(traj)))), ckpt.normalization, ckpt.model_config.n_actions)
    s = int(b["mask"].sum(1).max())
    return {k: v[:, :s] for k, v in b.items()}


def export_verified(ckpt: Any, out: Path, readers: list[str], *, force: bool = False, limit: int = 8,
                    cache_dir: Path | None = None, split: str | None = None, timeout: float = IMPORT_TIMEOUT_S,
                    bias_free: str = "affine", max_flip_rate: float | None = None) -> dict[str, Any]:
    """`strl-export --to nir --verify-with ...`: write the graph and its segments, then verify
    every segment with every reader; raises VerificationError (after writing) unless all are exact,
    or, with `max_flip_rate`, unless every segment ran and each reader's flip rate is at most it."""
    from strl.export.nir.writer import build_graph, export_nir
    from strl.export.output import VerificationError

    if timeout <= 0 or limit < 1:
        raise StrlError(f"--reader-timeout must be > 0 and --limit >= 1, got {timeout} and {limit}")
    summary = export_nir(ckpt, out, force=force, segments=True, bias_free=bias_free)
    model = ckpt.build_model()
    report = verify_with(build_graph(model, bias_free=bias_free), model, held_out_batch(ckpt, limit, cache_dir, split),
                         Path(out).with_name(Path(out).stem + ".segments"), readers, timeout)
    summary["verify_with"] = report
    if max_flip_rate is None:
        bad = [f"{r}: {v['exact']}/{v['segments_total']} segments spike-exact" for r, v in report.items()
               if v["exact"] != v["segments_total"]]
    else:
        bad = [f"{r}: {v['ran']}/{v['segments_total']} segments ran, flip rate {v['flip_rate']}"
               for r, v in report.items()
               if v["ran"] != v["segments_total"] or (v["flip_rate"] or 0.0) > max_flip_rate]
    if bad:
        raise VerificationError("; ".join(bad), summary)
    return summary
