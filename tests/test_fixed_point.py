"""export.loihi.fixed_point: bit for bit against lava-nc 0.10.0 (golden vectors, and live when
.venv-lava exists), against its own scalar reference, and refusing what Loihi cannot hold."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from strl.export.loihi import A_IN_LIMIT
from strl.export.loihi.fixed_point import (
    FixedPointOverflowError,
    LayerParams,
    SignMode,
    lif_steps,
    reference_run,
    resolve_backend,
    run_chain,
    truncate_weights,
)
from strl.export.loihi.lava.cases import Case, edge_cases, load_cases, random_cases, save_cases

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden" / "lava_fixed_pt.npz"
LAVA_PY = ROOT / ".venv-lava" / "bin" / "python"
V_MAX = (1 << 23) - 1


def layers_of(case: Case) -> list[LayerParams]:
    """Our parameters for a case: raw Lava weights clipped and truncated as Lava's Dense does."""
    return [
        LayerParams.from_lava(
            spec.weights, vth=spec.vth, weight_exp=spec.weight_exp, num_weight_bits=spec.num_weight_bits,
            sign_mode=SignMode(spec.sign_mode), du=spec.du, dv=spec.dv, bias_mant=spec.bias_mant,
            bias_exp=spec.bias_exp, graded=(i == 0 and case.graded),
        )
        for i, spec in enumerate(case.layers)
    ]


def assert_matches(case: Case, label: str, backend: str) -> None:
    trace = run_chain(layers_of(case), case.x, delay=True, backend=backend)
    assert len(case.results) == len(case.layers), f"{label}: no Lava results stored"
    for i, res in enumerate(case.results):
        for name, ours in (("u", trace.u[i][:, 0]), ("v", trace.v[i][:, 0]), ("s", trace.s[i][:, 0].astype(np.int64))):
            diff = np.argwhere(ours != res[name])
            assert diff.size == 0, f"{label} layer {i} {name}: first difference at (step, neuron) {tuple(diff[0])}"


GOLDEN_CASES = load_cases(GOLDEN)


def available(backend: str) -> bool:
    try:
        resolve_backend(backend)  # type: ignore[arg-type]
    except ValueError:
        return False
    return True


# Both backends, each run explicitly (numba skipped where it is not installed).
BACKENDS = [pytest.param(b, marks=pytest.mark.skipif(not available(b), reason="numba is not installed"))
            for b in ("numba", "ufunc")]
AVAILABLE = [b for b in ("numba", "ufunc") if available(b)]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("k", range(len(GOLDEN_CASES)))
def test_simulator_equals_golden_lava_vectors(k: int, backend: str) -> None:
    assert_matches(GOLDEN_CASES[k], f"golden case {k} ({GOLDEN_CASES[k].flavour})", backend)


def test_golden_vectors_cover_the_contract() -> None:
    cases = GOLDEN_CASES
    assert len(cases) >= 20 and all(c.x.shape[0] >= 200 and len(c.layers) >= 2 for c in cases)
    layers = [spec for c in cases for spec in c.layers]
    assert {spec.sign_mode for spec in layers} == {1, 2, 3}
    assert set(range(-7, 8)) <= {spec.weight_exp for spec in layers}
    assert any(np.any(spec.bias_mant != 0) for spec in layers)
    assert any(np.abs(spec.weights).max() > 255 for spec in layers), "some raw weights must need clipping"
    assert {c.graded for c in cases} == {True, False}
    results = [r for c in cases for r in c.results]
    assert sum(int((r["u"] < 0).sum()) for r in results) > 0, "negative currents"
    assert sum(int((r["v"] == -V_MAX).sum()) for r in results) > 0, "negative voltage saturation"
    # a jump in u larger than any one step's input (|a << 6| <= 2^23) is a 24-bit wrap
    wraps = sum(int((np.abs(np.diff(r["u"], axis=0)) > (1 << 23) + 4096).sum()) for r in results)
    assert wraps > 0, "current wrap"
    assert sum(int(r["s"].sum()) for r in results) > 1000, "spikes"
    assert GOLDEN.stat().st_size < 1_000_000


@pytest.mark.lava
@pytest.mark.skipif(not LAVA_PY.exists(), reason="no .venv-lava (run `make lava-env`; needs Python 3.10)")
def test_simulator_equals_live_lava(tmp_path: Path) -> None:
    cases = random_cases(seed=1, n_cases=20) + edge_cases()  # fresh random cases, not the golden ones
    halves = [cases[0::2], cases[1::2]]  # two Lava processes at once: the CI machine has 2 cores
    procs = []
    for h, part in enumerate(halves):
        save_cases(part, tmp_path / f"in{h}.npz")
        timing = ["--timing"] if h else []  # the benchmark's split run (1 step, then T - 1) must agree too
        procs.append(subprocess.Popen(
            [str(LAVA_PY), "-m", "strl.export.loihi.lava.reference", *timing, str(tmp_path / f"in{h}.npz"),
             str(tmp_path / f"out{h}.npz")],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    for proc in procs:
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, err[-2000:]
    for h in range(2):
        for k, case in enumerate(load_cases(tmp_path / f"out{h}.npz")):
            for backend in AVAILABLE:
                assert_matches(case, f"live case {2 * k + h} ({case.flavour}, {backend})", backend)
            assert np.isfinite(case.lava_steady_s) == bool(h)


def test_reference_command_refuses_missing_input(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "strl.export.loihi.lava.reference", str(tmp_path / "nope.npz"),
                           str(tmp_path / "o.npz")],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "does not exist" in proc.stderr


# ------------------------------------------------------------------ vectorised == scalar reference


@st.composite
def chains(draw):  # -> (layers, x, delay)
    n_layers = draw(st.integers(1, 3))
    widths = draw(st.lists(st.integers(1, 5), min_size=n_layers + 1, max_size=n_layers + 1))
    graded = draw(st.booleans())
    steps = draw(st.integers(1, 24))
    layers = []
    for i in range(n_layers):
        mode = draw(st.sampled_from(list(SignMode)))
        bits = draw(st.integers(1, 8))
        raw = np.array(draw(st.lists(st.integers(-300, 300), min_size=widths[i] * widths[i + 1],
                                     max_size=widths[i] * widths[i + 1]))).reshape(widths[i + 1], widths[i])
        layers.append(LayerParams.from_lava(
            raw, sign_mode=mode, num_weight_bits=bits,
            weight_exp=draw(st.integers(-8, 7)),
            vth=draw(st.one_of(st.integers(0, 300), st.integers(0, (1 << 17) - 1))),
            # the fast path special-cases decay factors 0, 4096 and powers of two: draw them often
            du=draw(st.one_of(st.sampled_from([4095, 4094, 3071, 2047, 0]), st.integers(0, 4095))),
            dv=draw(st.one_of(st.sampled_from([0, 2048, 3072, 4095]), st.integers(0, 4095))),
            bias_mant=draw(st.integers(-4096, 4095)), bias_exp=draw(st.integers(0, 7)),
            graded=graded and i == 0,
        ))
    hi = draw(st.sampled_from([1, 100, 5000, (1 << 23) - 1])) if graded else 1
    lo = -hi if graded else 0
    x = np.array(draw(st.lists(st.integers(lo, hi), min_size=steps * widths[0], max_size=steps * widths[0])))
    return layers, x.reshape(steps, widths[0]), draw(st.booleans())


@pytest.mark.parametrize("backend", BACKENDS)
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(chain=chains())
def test_vectorised_equals_scalar_reference(chain, backend: str) -> None:
    layers, x, delay = chain
    try:
        fast = run_chain(layers, x, delay=delay, backend=backend)
    except FixedPointOverflowError:
        assume(False)
    slow = reference_run(layers, x, delay=delay)
    for i in range(len(layers)):
        for name in ("u", "v", "s"):
            np.testing.assert_array_equal(getattr(fast, name)[i], getattr(slow, name)[i], err_msg=f"layer {i} {name}")


def test_batch_is_independent_samples() -> None:
    case = GOLDEN_CASES[3]
    layers = layers_of(case)
    rng = np.random.default_rng(0)
    x = (rng.random((50, 4, layers[0].n_in)) < 0.4).astype(np.int64)
    batched = run_chain(layers, x)
    for b in range(4):
        single = run_chain(layers, x[:, b])
        for i in range(len(layers)):
            np.testing.assert_array_equal(batched.v[i][:, b], single.v[i][:, 0])
            np.testing.assert_array_equal(batched.s[i][:, b], single.s[i][:, 0])


@pytest.mark.parametrize("backend", BACKENDS)
def test_record_false_gives_the_same_spikes_and_final_state(backend: str) -> None:
    case = GOLDEN_CASES[7]
    full = run_chain(layers_of(case), case.x, backend=backend)
    lean = run_chain(layers_of(case), case.x, record=False, backend=backend)
    for i in range(len(full.s)):
        np.testing.assert_array_equal(full.s[i], lean.s[i])
        np.testing.assert_array_equal(full.u[i][-1], lean.u[i])
        np.testing.assert_array_equal(full.v[i][-1], lean.v[i])


def test_weights_are_clipped_and_truncated_as_lava() -> None:
    raw = np.array([[300, -300, 3, -3, 1, -1]])
    assert LayerParams.from_lava(raw, vth=1).weights.tolist() == [[254, -256, 2, -4, 0, -2]]
    assert LayerParams.from_lava(raw, vth=1, sign_mode=SignMode.EXCITATORY).weights.tolist() == [[255, 0, 3, 0, 1, 0]]
    assert LayerParams.from_lava(raw, vth=1,
                                 sign_mode=SignMode.INHIBITORY).weights.tolist() == [[0, -255, 0, -3, 0, -1]]
    assert truncate_weights(np.array([-5, -7]), SignMode.INHIBITORY, 6).tolist() == [-4, -4]  # on |w|, toward 0


# ------------------------------------------------------------------ refusals

GOOD = dict(weights=np.array([[2, -4]]), vth=10)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(du=4096), "du"), (dict(du=-1), "du"), (dict(dv=5000), "dv"),
        (dict(vth=1 << 17), "vth"), (dict(vth=-1), "vth"), (dict(vth=1.5), "vth"),
        (dict(bias_mant=4096), "bias_mant"), (dict(bias_mant=-4097), "bias_mant"),
        (dict(bias_exp=8), "bias_exp"), (dict(bias_exp=-1), "bias_exp"),
        (dict(weight_exp=8), "weight_exp"), (dict(weight_exp=-9), "weight_exp"),
        (dict(num_weight_bits=9), "num_weight_bits"), (dict(num_weight_bits=0), "num_weight_bits"),
        (dict(sign_mode=0), "sign_mode"),
        (dict(weights=np.array([[3, 2]])), "grid"),  # odd weight in mixed 8-bit mode
        (dict(weights=np.array([[258, 2]])), "outside"),
        (dict(weights=np.array([[-2, 2]]), sign_mode=SignMode.EXCITATORY), "outside"),
        (dict(weights=np.array([[0.5, 2]])), "integers"),
        (dict(weights=np.array([2, 4])), "2-D"),
        (dict(bias_mant=np.array([1, 2, 3])), "shape"),
    ],
)
def test_out_of_range_parameters_are_refused(change: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        LayerParams(**{**GOOD, **change})


def test_parameters_are_frozen_and_read_only() -> None:
    layer = LayerParams(**GOOD)
    with pytest.raises(AttributeError):
        layer.vth = 3  # type: ignore[misc]
    with pytest.raises(ValueError):
        layer.weights[0, 0] = 8


@pytest.mark.parametrize(
    "x, graded, message",
    [
        (np.zeros((5, 3), dtype=np.int64), False, "shape"),
        (np.full((5, 2), 0.5), False, "integers"),
        (np.full((5, 2), 2), False, "binary"),
        (np.full((5, 2), 1 << 23), True, "2\\^23"),
        (np.zeros((0, 2), dtype=np.int64), False, "shape"),
    ],
)
def test_malformed_input_is_refused(x: np.ndarray, graded: bool, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        run_chain([LayerParams(**GOOD, graded=graded)], x)


@pytest.mark.parametrize("backend", BACKENDS)
def test_chain_shape_mismatch_and_overflow_are_refused(backend: str) -> None:
    with pytest.raises(ValueError, match="expects"):
        run_chain([LayerParams(**GOOD), LayerParams(weights=np.zeros((1, 3), dtype=np.int64), vth=1)],
                  np.zeros((4, 2), int),
                  backend=backend)
    big = LayerParams(weights=np.full((1, 2), 254), vth=1, weight_exp=7, graded=True)
    with pytest.raises(FixedPointOverflowError, match="2\\^17"):
        run_chain([big], np.full((3, 2), 10), backend=backend)
    ok = LayerParams(weights=np.full((1, 1), 2), vth=1, graded=True)
    run_chain([ok], np.full((3, 1), A_IN_LIMIT // 2), backend=backend)  # exactly at the limit is allowed


def test_backend_is_validated() -> None:
    layer, x = LayerParams(**GOOD), np.zeros((3, 2), dtype=np.int64)
    for bad in ("gpu", "Numba", None):
        with pytest.raises(ValueError, match="unknown backend"):
            run_chain([layer], x, backend=bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="unknown backend"):
            lif_steps(layer, x[:, None, :1], backend=bad)  # type: ignore[arg-type]
    assert resolve_backend("ufunc") == "ufunc"
    assert resolve_backend() == resolve_backend("auto") == ("numba" if available("numba") else "ufunc")


def test_numba_backend_is_refused_without_numba(monkeypatch: pytest.MonkeyPatch) -> None:
    import strl.export.loihi.fixed_point as fp

    monkeypatch.setattr(fp, "njit", None)  # as on a machine without the `fast` extra
    assert resolve_backend("auto") == "ufunc"
    with pytest.raises(ValueError, match="needs numba"):
        run_chain([LayerParams(**GOOD)], np.zeros((3, 2), dtype=np.int64), backend="numba")


@pytest.mark.parametrize("backend", BACKENDS)
def test_wrap_at_the_input_limit_matches_lava_semantics(backend: str) -> None:
    """a = -2^17 gives u = -2^23, which Lava wraps to +2^23 (u <= -2^23: u += 2^24); a = +2^17
    gives u = 2^23, kept (only u > 2^23 wraps). Both paths (du = 4095 and du < 4095) agree with
    the scalar reference, which transcribes Lava's two np.where lines."""
    for du in (4095, 0, 7):
        layer = LayerParams(weights=np.array([[2], [-2]]), vth=(1 << 17) - 1, du=du, dv=0, graded=True)
        x = np.full((6, 1), 1 << 16)
        fast, slow = run_chain([layer], x, delay=False, backend=backend), reference_run([layer], x, delay=False)
        assert fast.u[0][0, 0].tolist() == [1 << 23, 1 << 23]
        for name in ("u", "v", "s"):
            np.testing.assert_array_equal(getattr(fast, name)[0], getattr(slow, name)[0])


def test_lava_side_modules_import_without_torch() -> None:
    """export.loihi.lava runs in .venv-lava (no torch): its modules and export/__init__ must not need it."""
    code = ("import sys, export.loihi.lava.reference, export.loihi.lava.cases, export.loihi.lava.netx_run, "
            "export.loihi.fixed_point; assert 'torch' not in sys.modules")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much, HealthCheck.too_slow])
@given(chains(), st.sampled_from([1, 3, 4, 64]), st.integers(1, 3))
def test_skewed_schedule_equals_scalar_reference(chain, chunk: int, batch: int) -> None:
    """Chains whose layers share du and dv take the skewed schedule (several layers per ufunc);
    small chunks make every case cross chunk boundaries and the causal padding."""
    import strl.export.loihi.fixed_point as fp

    layers, x, delay = chain
    assume(len(layers) > 1)
    layers = [replace_decay(layer, layers[0].du, layers[0].dv) for layer in layers]
    rng = np.random.default_rng(len(x))
    xb = np.stack([x] + [rng.permutation(x) for _ in range(batch - 1)], axis=1)
    old, fp.SKEW_CHUNK = fp.SKEW_CHUNK, chunk
    try:
        fast = run_chain(layers, xb, delay=delay, backend="ufunc")  # the skewed schedule is the ufunc backend's
    except FixedPointOverflowError:
        assume(False)
    finally:
        fp.SKEW_CHUNK = old
    for b in range(batch):
        slow = reference_run(layers, xb[:, b], delay=delay)
        for i in range(len(layers)):
            for name in ("u", "v", "s"):
                np.testing.assert_array_equal(getattr(fast, name)[i][:, b], getattr(slow, name)[i][:, 0],
                                              err_msg=f"layer {i} {name}")


def replace_decay(layer: LayerParams, du: int, dv: int) -> LayerParams:
    return LayerParams(weights=layer.weights, vth=layer.vth, weight_exp=layer.weight_exp,
                       num_weight_bits=layer.num_weight_bits,
                       sign_mode=layer.sign_mode, du=du, dv=dv, bias_mant=layer.bias_mant, bias_exp=layer.bias_exp,
                       graded=layer.graded)
