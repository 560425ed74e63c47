"""Run Dense + LIF chains in lava-nc's bit-accurate models and record u, v and spikes per step.

The reference side of the contract in `strl.export.loihi.fixed_point`. Runs in the Python 3.10 Lava
environment (`make lava-env`) and imports only numpy, lava, `strl.export.loihi.lava.cases` and `strl.export.loihi`:

    .venv-lava/bin/python -m strl.export.loihi.lava.reference IN.npz OUT.npz [--monitor] [--timing]

IN.npz holds cases written by `strl.export.loihi.lava.cases.save_cases`; OUT.npz is the same cases with
Lava's results (`c<k>/l<i>/{u,v,s}`, shape (T, n_i)). Per case the network is
RingBuffer(x) -> Dense_0 -> LIF_0 -> Dense_1 -> LIF_1 -> ..., each Dense given the raw weights,
`weight_exp`, `num_weight_bits`, `sign_mode` and `num_message_bits` (24 when the input is
graded, else 0), each LIF `du`, `dv`, `vth`, `bias_mant`, `bias_exp`; it runs T steps under
`Loihi2SimCfg(select_tag="fixed_pt")`. Each LIF runs lava's own `PyLifModelBitAcc` through a
subclass that only copies u, v and the spikes after each step (fast); with `--monitor` they are
read through Lava `Monitor` processes instead (slow; both give identical files). `--timing`
stores each case's wall seconds of `run()` as `c<k>/lava_run_s` and the wall seconds of steps
2..T alone, after a first one-step `run()` has compiled and started everything, as
`c<k>/lava_steady_s` (benchmarks/).
The golden-vector regeneration command is in `strl.export.loihi.lava.cases`.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from strl.export.loihi import GRADED_MESSAGE_BITS
from strl.export.loihi.lava.cases import Case, load_cases, save_cases

__all__ = ["run_case", "recording_lif_model", "main"]


def _record_step(model, spikes) -> None:  # noqa: ANN001 - a lava process model
    """Keep this step's u, v and spikes; on the last step save them to the `record_path` proc param."""
    hist = model.__dict__.setdefault("_history", [])
    hist.append((model.u.copy(), model.v.copy(), np.asarray(spikes).copy()))
    if model.time_step == model.proc_params["record_steps"]:
        u, v, s = (np.stack(col) for col in zip(*hist))
        np.savez(model.proc_params["record_path"], u=u, v=v, s=s)


def recording_lif_model():
    """A process model for LIF that is lava's PyLifModelBitAcc, unchanged, plus a recorder.

    After every inherited `run_spk` it copies u, v and the spikes; on the last step it saves
    them to the npz path given as the LIF's `record_path` proc param. This avoids Monitor
    processes (one OS process each) and Var.get (one message per element), which together take
    most of a run's wall time; `--monitor` records through Monitors instead, for cross-checks.
    """
    from lava.magma.core.decorator import implements, requires, tag
    from lava.magma.core.resources import CPU
    from lava.magma.core.sync.protocols.loihi_protocol import LoihiProtocol
    from lava.proc.lif.models import PyLifModelBitAcc
    from lava.proc.lif.process import LIF

    @implements(proc=LIF, protocol=LoihiProtocol)
    @requires(CPU)
    @tag("bit_accurate_loihi", "fixed_pt")
    class RecordingPyLifModelBitAcc(PyLifModelBitAcc):
        def run_spk(self) -> None:
            super().run_spk()  # lava-nc's bit-accurate LIF step, untouched
            _record_step(self, self.s_out_buff)

    return RecordingPyLifModelBitAcc


def recording_lif_reset_model():
    """The same recorder on lava's PyLifResetModelBitAcc (LIFReset: u and v zeroed at the start of
    every step t with t % reset_interval == reset_offset), the model netx loads with a reset_interval."""
    from lava.magma.core.decorator import implements, requires, tag
    from lava.magma.core.resources import CPU
    from lava.magma.core.sync.protocols.loihi_protocol import LoihiProtocol
    from lava.proc.lif.models import PyLifResetModelBitAcc
    from lava.proc.lif.process import LIFReset

    @implements(proc=LIFReset, protocol=LoihiProtocol)
    @requires(CPU)
    @tag("bit_accurate_loihi", "fixed_pt")
    class RecordingPyLifResetModelBitAcc(PyLifResetModelBitAcc):
        def spiking_activation(self):  # noqa: ANN202 - keeps the step's spikes (this model sends them without a buffer)
            self._spikes = super().spiking_activation()
            return self._spikes

        def run_spk(self) -> None:
            super().run_spk()  # lava-nc's bit-accurate LIF-with-reset step, untouched
            _record_step(self, self._spikes)

    return RecordingPyLifResetModelBitAcc


def _build(case: Case, record_dir: Path | None):
    """The chain as Lava processes; returns [(lif, monitors or record path)] per layer."""
    from lava.proc.dense.process import Dense
    from lava.proc.io.source import RingBuffer
    from lava.proc.lif.process import LIF
    from lava.proc.monitor.process import Monitor
    from lava.utils.weightutils import SignMode

    steps = case.x.shape[0]
    src = RingBuffer(data=case.x.T.astype(np.int32))  # Lava: time is the last axis
    prev, probes = src.s_out, []
    for i, spec in enumerate(case.layers):
        dense = Dense(
            weights=spec.weights.astype(np.int32),
            weight_exp=spec.weight_exp,
            num_weight_bits=spec.num_weight_bits,
            sign_mode=SignMode(spec.sign_mode),
            num_message_bits=GRADED_MESSAGE_BITS if (i == 0 and case.graded) else 0,
        )
        n = spec.weights.shape[0]
        extra = {} if record_dir is None else {"record_path": str(record_dir / f"l{i}.npz"), "record_steps": steps}
        lif = LIF(shape=(n,), du=spec.du, dv=spec.dv, vth=spec.vth,
                  bias_mant=spec.bias_mant.astype(np.int32), bias_exp=spec.bias_exp.astype(np.int32), **extra)
        prev.connect(dense.s_in)
        dense.a_out.connect(lif.a_in)
        prev = lif.s_out
        if record_dir is None:
            monitors = {}
            for name, target in (("u", lif.u), ("v", lif.v), ("s", lif.s_out)):
                mon = Monitor()
                mon.probe(target, steps)
                monitors[name] = mon
            probes.append((lif, monitors))
        else:
            probes.append((lif, Path(extra["record_path"])))
    return probes


def run_case(case: Case, monitor: bool = False, split: bool = False
             ) -> tuple[list[dict[str, np.ndarray]], float, float]:
    """Run one case in lava-nc fixed_pt; return per-layer {u, v, s} (T, n), the wall seconds of
    `run()` and (split=True, T > 1) the wall seconds of steps 2..T alone: the run is then `run(1 step)`, which compiles
    and starts the processes, and `run(T - 1 steps)`, timed on its own (NaN otherwise)."""
    import tempfile

    from lava.magma.core.run_conditions import RunSteps
    from lava.magma.core.run_configs import Loihi2SimCfg
    from lava.proc.lif.process import LIF

    with tempfile.TemporaryDirectory(prefix="strl_lava_") as tmp:
        probes = _build(case, None if monitor else Path(tmp))
        cfg = (Loihi2SimCfg(select_tag="fixed_pt") if monitor else
               Loihi2SimCfg(select_tag="fixed_pt", exception_proc_model_map={LIF: recording_lif_model()}))
        first = probes[0][0]
        start = time.perf_counter()
        steps, steady = case.x.shape[0], float("nan")
        if split and steps > 1:
            first.run(condition=RunSteps(num_steps=1), run_cfg=cfg)
            warm = time.perf_counter()
            first.run(condition=RunSteps(num_steps=steps - 1), run_cfg=cfg)
            steady = time.perf_counter() - warm
        else:
            first.run(condition=RunSteps(num_steps=steps), run_cfg=cfg)
        seconds = time.perf_counter() - start
        try:
            results = []
            for lif, rec in probes:
                if monitor:
                    layer = {}
                    for name, mon in rec.items():
                        (values,) = mon.get_data()[lif.name].values()
                        layer[name] = np.rint(values).astype(np.int64)  # float64 from Monitor, exact here
                else:
                    with np.load(rec) as data:
                        layer = {name: data[name].astype(np.int64) for name in ("u", "v", "s")}
                results.append(layer)
        finally:
            first.stop()
    return results, seconds, steady


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    flags = {flag for flag in ("--monitor", "--timing") if flag in args}
    args = [a for a in args if a not in flags]
    monitor, timing = "--monitor" in flags, "--timing" in flags
    if args[:1] in (["-h"], ["--help"]):
        print(__doc__)
        return 0
    if len(args) != 2:
        print("error: usage: python -m strl.export.loihi.lava.reference IN.npz OUT.npz [--monitor] [--timing]",
              file=sys.stderr)
        return 2
    src, out = Path(args[0]), Path(args[1])
    if not src.is_file():
        print(f"error: input file {src} does not exist", file=sys.stderr)
        return 2
    cases = load_cases(src)
    total = 0.0
    for case in cases:
        case.results, seconds, steady = run_case(case, monitor=monitor, split=timing)
        total += seconds
        if timing:  # off by default: regenerated golden files hold only deterministic data
            case.lava_run_s, case.lava_steady_s = seconds, steady
    save_cases(cases, out)
    print(f"ran {len(cases)} cases in lava-nc fixed_pt ({total:.2f} s of run time); wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
