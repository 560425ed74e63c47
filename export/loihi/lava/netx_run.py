"""Run a lava-dl netx file (as `strl-export --to netx` writes) in lava-nc's bit-accurate models.

Runs in the Python 3.10 Lava environment (`make lava-env`: lava-nc 0.10.0 and lava-dl 0.6.0
installed with --no-deps, so without torch):

    .venv-lava/bin/python -m strl.export.loihi.lava.netx_run [--reset-interval T_s [--reset-offset O]]
        NET IN.npz OUT.npz [...]

With --reset-interval the network is loaded with lava-dl's LIFReset (`Network(..., reset_interval,
reset_offset)`: every T_s steps, one step later per layer), as a token-per-T_s stream runs.
IN holds x (T, n_in) integers; OUT gets l<i>_u, l<i>_v, l<i>_s (T, n_i) of every layer, step by
step. It imports `lava.lib.dl.netx.hdf5` with lava-dl's torch-only modules (slayer's RF neuron
helper, netx's sequential modules) replaced by stubs that refuse to be used, loads the file with
`netx.hdf5.Network`, drives `Network.inp` from a `RingBuffer` under
`Loihi2SimCfg(select_tag="fixed_pt")` and records each layer's u, v and spikes after every step
through `strl.export.loihi.lava.reference`'s recording LIF model. The writer side is `strl.export.loihi.netx`; its
`run_fixed` is our simulator on the same file's parameters (tests/test_export_netx.py compares
the two bit for bit).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from strl.export.loihi import GRADED_MESSAGE_BITS
from strl.files import atomic_write

__all__ = ["run_lava", "main"]


def _import_netx() -> Any:
    """`lava.lib.dl.netx.hdf5` without torch: lava-dl's torch-only modules become stubs."""
    import importlib
    import importlib.util
    import types

    if "lava.lib.dl.netx.hdf5" in sys.modules:
        return sys.modules["lava.lib.dl.netx.hdf5"]
    spec = importlib.util.find_spec("lava.lib.dl.netx")
    if spec is None or not spec.submodule_search_locations:
        raise ImportError("lava-dl is not installed (make lava-env installs it with --no-deps)")
    netx_dir = list(spec.submodule_search_locations)[0]

    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise NotImplementedError("needs lava-dl's slayer (torch), which this environment does not have")

    for name, path in (("lava.lib.dl.netx", netx_dir), ("lava.lib.dl.slayer", None),
                       ("lava.lib.dl.slayer.neuron", None)):
        if name not in sys.modules or getattr(sys.modules[name], "__strl_stub__", False):
            mod = types.ModuleType(name)
            mod.__path__ = [path] if path else []  # a package whose __init__ (which imports torch) is skipped
            mod.__strl_stub__ = True  # type: ignore[attr-defined]
            sys.modules[name] = mod
    rf = types.ModuleType("lava.lib.dl.slayer.neuron.rf")
    rf.neuron_params = refuse  # type: ignore[attr-defined]  # only RF neurons use it
    sys.modules.setdefault("lava.lib.dl.slayer.neuron.rf", rf)
    # Lava's compiler imports every module beside a process's file to find its models; netx's
    # sequential_modules (torch) is one of them and holds no process model.
    seq = types.ModuleType("lava.lib.dl.netx.sequential_modules")
    seq.__file__ = str(Path(netx_dir) / "sequential_modules.py")  # the compiler asks where it lives
    sys.modules.setdefault(seq.__name__, seq)
    return importlib.import_module("lava.lib.dl.netx.hdf5")


def run_lava(net_path: Path, x: np.ndarray, reset_interval: int | None = None,
             reset_offset: int = 0) -> list[dict[str, np.ndarray]]:
    """Load a netx file with `netx.hdf5.Network` (with lava-dl's periodic LIF reset when
    `reset_interval` is given), run it on x (T, n_in) in fixed_pt; per layer {u, v, s}."""
    import tempfile

    import h5py
    from lava.magma.core.run_conditions import RunSteps
    from lava.magma.core.run_configs import Loihi2SimCfg
    from lava.proc.io.source import RingBuffer
    from lava.proc.lif.process import LIF, LIFReset

    from strl.export.loihi.lava.reference import recording_lif_model, recording_lif_reset_model

    hdf5 = _import_netx()
    steps = x.shape[0]
    with h5py.File(net_path, "r") as f:
        graded = json.loads(f.attrs["strl"])["input"] == "graded" if "strl" in f.attrs else False
    reset = {} if reset_interval is None else {"reset_interval": reset_interval, "reset_offset": reset_offset}
    net = hdf5.Network(net_config=str(net_path), input_message_bits=GRADED_MESSAGE_BITS if graded else 0, **reset)
    with tempfile.TemporaryDirectory(prefix="strl_netx_") as tmp:
        paths = []
        for i, block in enumerate(net.layers):
            p = Path(tmp) / f"l{i}.npz"
            block.neuron.proc_params.overwrite("record_path", str(p))
            block.neuron.proc_params.overwrite("record_steps", steps)
            paths.append(p)
        src = RingBuffer(data=np.asarray(x, dtype=np.int32).T)  # time last
        src.s_out.connect(net.inp)
        cfg = Loihi2SimCfg(select_tag="fixed_pt", exception_proc_model_map={LIF: recording_lif_model(),
                                                                           LIFReset: recording_lif_reset_model()})
        net.run(condition=RunSteps(num_steps=steps), run_cfg=cfg)
        net.stop()
        out = []
        for p in paths:
            with np.load(p) as d:
                out.append({k: d[k].astype(np.int64) for k in ("u", "v", "s")})
    return out


def main(argv: list[str] | None = None) -> int:
    """python -m strl.export.loihi.lava.netx_run NET IN.npz OUT.npz [NET IN.npz OUT.npz ...]; 0 ok, 2 bad input."""
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] in (["-h"], ["--help"]):
        print(__doc__)
        return 0
    reset: dict[str, int] = {}
    while args[:1] and args[0] in ("--reset-interval", "--reset-offset"):
        if len(args) < 2 or not args[1].lstrip("-").isdigit():
            print(f"error: {args[0]} needs an integer", file=sys.stderr)
            return 2
        reset[args[0][2:].replace("-", "_")] = int(args[1])
        args = args[2:]
    if "reset_offset" in reset and "reset_interval" not in reset:
        print("error: --reset-offset needs --reset-interval", file=sys.stderr)
        return 2
    if not args or len(args) % 3:
        print("error: usage: python -m strl.export.loihi.lava.netx_run NET IN.npz OUT.npz [NET IN.npz OUT.npz ...]",
              file=sys.stderr)
        return 2
    jobs = [tuple(Path(a) for a in args[i:i + 3]) for i in range(0, len(args), 3)]
    for net, src, _ in jobs:
        for p in (net, src):
            if not p.is_file():
                print(f"error: {p}: no such file", file=sys.stderr)
                return 2
    for net, src, dst in jobs:
        with np.load(src) as d:
            x = d["x"]
        layers = run_lava(net, x, **reset)
        arrays = {f"l{i}_{k}": v for i, layer in enumerate(layers) for k, v in layer.items()}
        atomic_write(dst, lambda fh, arrays=arrays: np.savez(fh, **arrays))
        print(f"ran {net.name} for {x.shape[0]} steps in lava-nc fixed_pt via lava-dl netx; wrote {dst}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
