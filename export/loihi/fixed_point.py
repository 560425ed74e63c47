"""Bit-accurate fixed-point simulation of Lava `Dense` + `LIF` chains (docs/deploying.md).

Integer-only (numpy int64), vectorised over time-independent work, batch and neurons, and equal
bit for bit to lava-nc 0.10.0's `PyDenseModelBitAcc` (`lava/proc/dense/models.py`) and
`PyLifModelBitAcc` (`lava/proc/lif/models.py`) run with `Loihi2SimCfg(select_tag="fixed_pt")`.
Read from that source; per Dense + LIF layer and step t, all integers:

Dense (weights clipped and truncated once, `lava/utils/weightutils.py`):
    sign mode    mixed [-256, 255], excitatory [0, 255], inhibitory [-255, 0]  (clip_weights)
    truncation   k = 8 - num_weight_bits + (1 if mixed); w = (w >> k) << k, on |w| if inhibitory
    a_t          (W x_t) << weight_exp if weight_exp > 0 else (W x_t) >> -weight_exp  (floor)
    delay        Dense sends last step's sum: the LIF sees a_{t-1} (a_0 = 0); one step per Dense
LIF (PyLifModelBitAcc; ds_offset = 1, dm_offset = 0):
    p = u * (4096 - (du + 1));   u = sign(p) * (|p| >> 12)            (truncation toward 0)
    u = u + (a << 6);  u > 2^23: u -= 2^24;  u <= -2^23: u += 2^24    (24-bit wrap)
    q = v * (4096 - dv);         v = sign(q) * (|q| >> 12) + u + (bias_mant << bias_exp)
    v = clip(v, -(2^23 - 1), 2^23 - 1);   s = v > (vth << 6);   v[s] = 0   (u is kept)

Input to the first Dense is binary spikes (num_message_bits = 0; Lava turns any non-zero into
1, we refuse non-binary input instead) or graded spikes (num_message_bits > 0, integers).

Range contract (every limit here is a named constant of `strl.export.loihi`, with its source). A
value Loihi cannot hold is refused with `ValueError` when a `LayerParams` is built (du, dv:
12-bit unsigned; vth: 17-bit unsigned; bias_mant: 13-bit signed; bias_exp: 0..7; weight_exp:
-8..7; weights: 8-bit in their sign mode and on the `num_weight_bits` grid;
`LayerParams.from_lava` clips and truncates raw weights as Lava does). At run time the synaptic
input of a step must satisfy |a| <= 2^17 (`A_IN_LIMIT`): then `a << 6` moves u by at most 2^23,
the single wrap above keeps u inside 24 bits and lava-nc's int32 arithmetic is exact; beyond
it lava-nc itself stops being a 24-bit machine (one wrap of a too-large sum, int32 overflow), so
`run_chain` raises `FixedPointOverflowError` rather than guess.

`run_chain` is the fast path: each Dense is one BLAS product over all steps, then one of two
backends, chosen per call with `backend=`: "numba" (the `fast` extra) runs one compiled kernel
per layer that applies the weight exponent, the delay and the LIF recursion (vectorised across
neurons, cached on disk after the first compile); "ufunc" runs a loop of in-place numpy ufuncs
with the same arithmetic; "auto" (the default) is numba where it is installed. Both backends
are tested on the same golden vectors. `reference_step` / `reference_run` are a slow scalar
pure-Python transcription of the same equations, kept beside it and compared bit for bit.
"""

from __future__ import annotations

import functools
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from enum import IntEnum
from typing import Literal, Sequence, get_args

import numpy as np

from strl.errors import ConfigError, StrlError
from strl.export.loihi import (
    A_IN_LIMIT,
    ACT_SHIFT,
    BIAS_EXP_MAX,
    BIAS_EXP_MIN,
    BIAS_MANT_MAX,
    BIAS_MANT_MIN,
    DECAY_MAX,
    DECAY_SHIFT,
    DECAY_UNITY,
    DM_OFFSET,
    DS_OFFSET,
    DU_NO_MEMORY,
    GRADED_LIMIT,
    NUM_WEIGHT_BITS_MIN,
    UV_HALF,
    UV_WRAP,
    V_MAX,
    VTH_MAX,
    VTH_SHIFT,
    WEIGHT_BITS,
    WEIGHT_EXP_MAX,
    WEIGHT_EXP_MIN,
    WEIGHT_RANGE_EXCITATORY,
    WEIGHT_RANGE_INHIBITORY,
    WEIGHT_RANGE_MIXED,
)

__all__ = [
    "SignMode",
    "LayerParams",
    "ChainTrace",
    "FixedPointOverflowError",
    "clip_weights",
    "truncate_weights",
    "dense_current",
    "Backend",
    "BACKENDS",
    "resolve_backend",
    "lif_steps",
    "run_chain",
    "reference_step",
    "reference_run",
]


class SignMode(IntEnum):
    """Weight sign modes, numbered as `lava.utils.weightutils.SignMode`."""

    MIXED = 1
    EXCITATORY = 2
    INHIBITORY = 3


class FixedPointOverflowError(StrlError, ValueError):
    """A run left the range in which lava-nc's fixed-point models are a 24-bit machine."""


def _weight_range(sign_mode: SignMode) -> tuple[int, int]:
    """Closed range of 8-bit weights in a sign mode (lava clip_weights with num_bits=8)."""
    return {SignMode.MIXED: WEIGHT_RANGE_MIXED, SignMode.EXCITATORY: WEIGHT_RANGE_EXCITATORY,
            SignMode.INHIBITORY: WEIGHT_RANGE_INHIBITORY}[sign_mode]


def clip_weights(weights: np.ndarray, sign_mode: SignMode) -> np.ndarray:
    """Clip integer weights to the 8-bit range of their sign mode, as lava's `clip_weights`."""
    lo, hi = _weight_range(SignMode(sign_mode))
    return np.clip(np.asarray(weights, dtype=np.int64), lo, hi)


def truncate_weights(weights: np.ndarray, sign_mode: SignMode, num_weight_bits: int) -> np.ndarray:
    """Drop low bits as lava's `truncate_weights`: floor shifts, on the magnitude if inhibitory."""
    sign_mode = SignMode(sign_mode)
    w = np.asarray(weights, dtype=np.int64)
    k = WEIGHT_BITS - num_weight_bits + int(sign_mode == SignMode.MIXED)
    if sign_mode == SignMode.INHIBITORY:
        return -(((-w) >> k) << k)
    return (w >> k) << k


def _int_array(name: str, value: object, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """A read-only int64 copy of `value`; refuses non-integers and wrong shapes."""
    arr = np.asarray(value)
    if arr.dtype == bool:
        arr = arr.astype(np.int64)
    if not np.issubdtype(arr.dtype, np.integer):
        if not (np.issubdtype(arr.dtype, np.floating) and np.all(np.isfinite(arr)) and np.all(arr == np.round(arr))):
            raise ValueError(f"{name} must hold integers, got dtype {arr.dtype} with non-integer values")
    arr = arr.astype(np.int64)
    if shape is not None:
        try:
            arr = np.broadcast_to(arr, shape)
        except ValueError:
            raise ValueError(f"{name} has shape {arr.shape}, expected {shape} or a scalar") from None
    arr = np.array(arr)  # own, contiguous copy
    arr.flags.writeable = False
    return arr


def _check_range(name: str, arr: np.ndarray, lo: int, hi: int) -> None:
    if arr.size and (arr.min() < lo or arr.max() > hi):
        bad = arr.min() if arr.min() < lo else arr.max()
        raise ValueError(f"{name} = {int(bad)} is outside [{lo}, {hi}], which Loihi cannot hold")


@dataclass(frozen=True, eq=False)
class LayerParams:
    """Integer parameters of one Lava `Dense` (n_out x n_in) feeding one `LIF` of n_out neurons.

    Holds exactly what the chip holds: `weights` are 8-bit mantissas already clipped to the sign
    mode and on the `num_weight_bits` grid (use `from_lava` to clip and truncate raw weights the
    way Lava's Dense does). Effective synaptic weight = weights * 2^weight_exp. Threshold: a
    spike when v > vth << 6. Bias added to v each step: bias_mant << bias_exp (per neuron).
    `graded` is Lava's num_message_bits > 0 on this Dense (integer input instead of 0/1).
    """

    weights: np.ndarray
    vth: int
    weight_exp: int = 0
    num_weight_bits: int = WEIGHT_BITS
    sign_mode: SignMode = SignMode.MIXED
    du: int = DU_NO_MEMORY
    dv: int = 0
    bias_mant: np.ndarray | int = 0
    bias_exp: np.ndarray | int = 0
    graded: bool = False

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        w = _int_array("weights", self.weights)
        if w.ndim != 2 or 0 in w.shape:
            raise ValueError(f"weights must be a non-empty 2-D (n_out, n_in) array, got shape {w.shape}")
        set_(self, "weights", w)
        for name, lo, hi in (
            ("vth", 0, VTH_MAX),
            ("du", 0, DECAY_MAX),
            ("dv", 0, DECAY_MAX),
            ("weight_exp", WEIGHT_EXP_MIN, WEIGHT_EXP_MAX),
            ("num_weight_bits", NUM_WEIGHT_BITS_MIN, WEIGHT_BITS),
        ):
            value = getattr(self, name)
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name} must be an int, got {value!r}")
            _check_range(name, np.asarray(value), lo, hi)
            set_(self, name, int(value))
        try:
            set_(self, "sign_mode", SignMode(self.sign_mode))
        except ValueError:
            raise ValueError(f"sign_mode must be one of {[m.name for m in SignMode]}, got {self.sign_mode!r}") from None
        lo, hi = _weight_range(self.sign_mode)
        _check_range(f"a weight in sign mode {self.sign_mode.name}", w, lo, hi)
        off_grid = w != truncate_weights(w, self.sign_mode, self.num_weight_bits)
        if off_grid.any():
            raise ValueError(
                f"weight {int(w[off_grid][0])} is not on the {self.num_weight_bits}-bit {self.sign_mode.name} grid "
                "(Loihi cannot hold it); use LayerParams.from_lava to truncate as Lava does"
            )
        n = w.shape[0]
        bm = _int_array("bias_mant", self.bias_mant, (n,))
        be = _int_array("bias_exp", self.bias_exp, (n,))
        _check_range("bias_mant", bm, BIAS_MANT_MIN, BIAS_MANT_MAX)
        _check_range("bias_exp", be, BIAS_EXP_MIN, BIAS_EXP_MAX)
        set_(self, "bias_mant", bm)
        set_(self, "bias_exp", be)
        set_(self, "graded", bool(self.graded))

    @functools.cached_property
    def _row_abs_max(self) -> int:
        """max over neurons of sum |w| (bounds every partial sum of W x)."""
        return int(np.abs(self.weights).sum(axis=1).max())

    def _w_t(self, dtype: type) -> np.ndarray:
        """Transposed weights as exact floats (|w| <= 256), built once per dtype on first use."""
        cache = self.__dict__.setdefault("_w_t_cache", {})
        if dtype not in cache:
            cache[dtype] = np.ascontiguousarray(self.weights.T.astype(dtype))
            cache[dtype].flags.writeable = False
        return cache[dtype]

    @classmethod
    def from_lava(cls, weights: np.ndarray, **kwargs: object) -> "LayerParams":
        """Build from raw Dense weights, clipping and truncating them as lava-nc's Dense does."""
        mode = SignMode(kwargs.get("sign_mode", SignMode.MIXED))
        bits = int(kwargs.get("num_weight_bits", WEIGHT_BITS))  # type: ignore[call-overload]
        w = truncate_weights(clip_weights(_int_array("weights", weights), mode), mode, bits)
        return cls(weights=w, **kwargs)  # type: ignore[arg-type]

    @property
    def n_in(self) -> int:
        return int(self.weights.shape[1])

    @property
    def n_out(self) -> int:
        return int(self.weights.shape[0])

    @property
    def effective_bias(self) -> np.ndarray:
        """bias_mant << bias_exp, added to v every step (PyLifModelBitAcc.scale_bias)."""
        return self.bias_mant << self.bias_exp


@dataclass(frozen=True)
class ChainTrace:
    """Per-layer state after every step: u[l], v[l], s[l] of shape (T, B, n_l), int64 / bool."""

    u: list[np.ndarray]
    v: list[np.ndarray]
    s: list[np.ndarray]


def _shift(a: np.ndarray, exp: int) -> np.ndarray:
    """Lava's weight-exponent scaling: left shift, or arithmetic (floor) right shift."""
    return a << exp if exp > 0 else a >> -exp


def _decay(x: np.ndarray, keep: int, out: np.ndarray, tmp: np.ndarray) -> np.ndarray:
    """out = sign(p) * (|p| >> 12) with p = x * keep: Lava's decay, truncated toward zero.

    Computed as (p + (2^k - 1 if p < 0 else 0)) >> k, the truncation toward zero of p / 2^k.
    When keep is a power of two, 2^m, the product is skipped and k = 12 - m (alpha = 0.5 gives
    keep = 2048, k = 1: out = (x - (x >> 63)) >> 1).
    """
    if keep == 0:
        return np.multiply(x, 0, out=out)
    if keep == DECAY_UNITY:
        np.copyto(out, x)
        return out
    m = keep.bit_length() - 1
    if keep == 1 << m:
        p, k = x, DECAY_SHIFT - m
    else:
        p, k = np.multiply(x, keep, out=out), DECAY_SHIFT
    np.right_shift(p, 63, out=tmp)  # -1 where p < 0, else 0
    if k == 1:
        np.subtract(p, tmp, out=out)
    else:
        np.bitwise_and(tmp, (1 << k) - 1, out=tmp)
        np.add(p, tmp, out=out)
    return np.right_shift(out, k, out=out)


def _wrap24(u: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Lava's single 24-bit wrap (u > 2^23: -2^24; u <= -2^23: +2^24) for u in [-2^24, 2^24].

    On that domain it equals ((u + 2^23 - 1) mod 2^24) - (2^23 - 1), three ufuncs; the |a| <= 2^17
    contract keeps u there (|decayed u| <= 2^23 and |a << 6| <= 2^23).
    """
    np.add(u, UV_HALF - 1, out=out)
    np.bitwise_and(out, UV_WRAP - 1, out=out)
    return np.subtract(out, UV_HALF - 1, out=out)


def _dense_acc(layer: LayerParams, x: np.ndarray) -> np.ndarray:
    """W x as exact floats, shape x.shape[:-1] + (n_out,), before the weight exponent.

    The product runs in float BLAS on integers, where every partial sum is bounded by
    max|x| * max_row sum|w|: float32 when that bound is below 2^24 (spikes into fewer than 2^16
    inputs), else float64 (exact below 2^53: |x| < 2^23, |w| <= 256, n_in < 2^22). Boolean x
    (spikes of a LIF layer) is read as 0/1. The product runs on x flattened to 2-D: numpy treats
    a 3-D @ 2-D product as a stack of row-vector products, about 7x slower for one sequence.
    """
    x_max = 1 if x.size == 0 or x.dtype == bool else int(np.abs(x).max())
    bound = x_max * layer._row_abs_max
    if bound >= 1 << 53:
        raise FixedPointOverflowError(f"W x may reach {bound}, beyond exact integer accumulation (2^53)")
    dtype = np.float32 if bound < 1 << 24 else np.float64
    acc = x.reshape(-1, x.shape[-1]).astype(dtype) @ layer._w_t(dtype)
    return acc.reshape(x.shape[:-1] + (layer.n_out,))


@functools.cache
def _blas_controller() -> object | None:
    """threadpoolctl's handle on the BLAS libraries loaded (numpy's), or None without threadpoolctl
    (the Lava interpreter installs this package without dependencies)."""
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # pragma: no cover - the Lava interpreter
        return None
    return ThreadpoolController()


def one_blas_thread() -> AbstractContextManager[object]:
    """The context `run_chain` computes in: numpy's BLAS on one thread. Its products are small
    (T B x 200 x 200: 80 MFLOP for one sequence of 1000 steps) and a BLAS thread pool that waits
    for a second core loses far more than it gains: 28 ms against 0.82 ms for that product on a
    2-core AMD EPYC shared with other jobs (OpenBLAS 0.3.31, SkylakeX kernels, load average 12)."""
    controller = _blas_controller()
    return nullcontext() if controller is None else controller.limit(limits=1, user_api="blas")


def dense_current(layer: LayerParams, x: np.ndarray) -> np.ndarray:
    """Synaptic input a = (W x) scaled by 2^weight_exp, for x of shape (..., n_in); int64."""
    return _shift(_dense_acc(layer, x).astype(np.int64), layer.weight_exp)


try:  # numba is optional: with it Dense scaling, delay and the LIF recursion are one compiled loop
    from numba import njit
except ImportError:  # pragma: no cover - exercised where numba is absent
    njit = None

Backend = Literal["auto", "numba", "ufunc"]  # the `backend=` of lif_steps, run_chain and their callers
BACKENDS: tuple[str, ...] = get_args(Backend)


def resolve_backend(backend: Backend = "auto") -> Literal["numba", "ufunc"]:
    """The backend a `backend=` value runs: "numba" or "ufunc" ("auto": numba where it is installed).

    Raises ValueError for a name not in BACKENDS, and for "numba" where numba is not installed
    (asking for the compiled kernel explicitly should not silently time the ufunc loop).
    """
    if backend not in BACKENDS:
        raise ConfigError(f"unknown backend {backend!r}: expected one of {', '.join(map(repr, BACKENDS))}")
    if backend == "auto":
        return "numba" if njit is not None else "ufunc"
    if backend == "numba" and njit is None:
        raise ConfigError("backend 'numba' needs numba, which is not installed (pip install 'strl[fast]'), "
                         "or use backend 'ufunc' or 'auto'")
    return backend


def _jit(fn):  # noqa: ANN001, ANN202
    """numba-compile `fn`, cached on disk; where no cache location is writable (numba raises
    RuntimeError at decoration), compile once per process instead."""
    try:
        return njit(cache=True, nogil=True, boundscheck=False)(fn)
    except RuntimeError:  # pragma: no cover - read-only installs
        return njit(nogil=True, boundscheck=False)(fn)


if njit is not None:

    @_jit
    def _lif_kernel(acc, weight_exp, delay, bias, u_keep, v_keep, vth, u_all, v_all, s_all):  # noqa: ANN001, ANN202
        """Lava's Dense output stage and PyLifModelBitAcc step over (T, B, n); returns max |a|.

        acc (T, B, n) is W x (ints, possibly as exact floats); a_t = acc_t scaled by 2^weight_exp,
        taken from step t - 1 when delay. Time is the outer loop and neurons the inner one, with
        the branches written as selects, so the compiler vectorises across neurons: sign(p) *
        (|p| >> 12) is ((|p| >> 12) ^ m) - m with m = p >> 63 (-1 if p < 0, else 0).
        """
        steps, batch, n = acc.shape
        u = np.zeros((batch, n), dtype=np.int64)
        v = np.zeros((batch, n), dtype=np.int64)
        a_max = 0
        for t in range(steps):
            src = t - 1 if delay else t
            for b in range(batch):
                for j in range(n):
                    a = np.int64(acc[src, b, j]) if src >= 0 else np.int64(0)
                    a = a << weight_exp if weight_exp > 0 else a >> -weight_exp
                    a_max = max(a_max, abs(a))
                    p = u[b, j] * u_keep
                    m = p >> 63
                    uj = ((((p ^ m) - m) >> DECAY_SHIFT) ^ m) - m + (a << ACT_SHIFT)
                    uj -= (uj > UV_HALF) * UV_WRAP  # one 24-bit wrap
                    uj += (uj <= -UV_HALF) * UV_WRAP
                    p = v[b, j] * v_keep
                    m = p >> 63
                    vj = ((((p ^ m) - m) >> DECAY_SHIFT) ^ m) - m + uj + bias[j]
                    vj = min(max(vj, -V_MAX), V_MAX)
                    spiked = vj > vth
                    vj = 0 if spiked else vj
                    u[b, j] = uj
                    v[b, j] = vj
                    u_all[t, b, j] = uj
                    v_all[t, b, j] = vj
                    s_all[t, b, j] = spiked
        return a_max

else:
    _lif_kernel = None


def _lif_compiled(layer: LayerParams, acc: np.ndarray, weight_exp: int, delay: bool
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Run `_lif_kernel` on acc of shape (T, B, n); return u, v, s of every step and max |a|."""
    if acc.ndim != 3 or acc.shape[-1] != layer.n_out:
        raise ValueError(f"synaptic input must have shape (T, B, {layer.n_out}), got {acc.shape}")
    acc = np.ascontiguousarray(acc)
    u_all = np.empty(acc.shape, dtype=np.int64)
    v_all = np.empty(acc.shape, dtype=np.int64)
    s_all = np.empty(acc.shape, dtype=bool)
    u_keep = DECAY_UNITY - (layer.du + DS_OFFSET)
    v_keep = DECAY_UNITY - (layer.dv + DM_OFFSET)
    a_max = _lif_kernel(acc, weight_exp, delay, layer.effective_bias, u_keep, v_keep, int(layer.vth) << VTH_SHIFT,
                        u_all, v_all, s_all)
    return u_all, v_all, s_all, int(a_max)


def _lif_steps_compiled(layer: LayerParams, a: np.ndarray, record: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`lif_steps` through the compiled kernel (same arithmetic, one pass over time and neurons)."""
    steps = a.shape[0]
    u_all, v_all, s_all, _ = _lif_compiled(layer, a.reshape(steps, -1, layer.n_out), 0, False)
    u_all, v_all, s_all = (x.reshape(a.shape) for x in (u_all, v_all, s_all))
    if not record:
        return u_all[-1].copy(), v_all[-1].copy(), s_all
    return u_all, v_all, s_all


def _ufunc_step(u_prev: np.ndarray, v_prev: np.ndarray, a6_t: np.ndarray, drive_t: np.ndarray | None, bias: np.ndarray,
                vth: np.ndarray | int, u_keep: int, v_keep: int, clip_low: bool, u: np.ndarray | None, v: np.ndarray,
                s: np.ndarray, tmp: np.ndarray) -> None:
    """One LIF step in place (the ufunc path's arithmetic, shared by both schedules).

    u = wrap(trunc(u_prev * u_keep / 4096) + (a << 6)) unless drive_t (u + bias, known up front
    when du = 4095) is given; v = clip(trunc(v_prev * v_keep / 4096) + u + bias); s = v > vth << 6;
    v = 0 where s. Upper saturation is not computed: vth << 6 <= (2^17 - 1) * 64 < 2^23 - 1, so a
    v above 2^23 - 1 spikes and resets to 0 whether clipped or not. The lower bound is real.
    """
    if drive_t is None:
        _decay(u_prev, u_keep, out=u, tmp=tmp)
        np.add(u, a6_t, out=u)
        _wrap24(u, out=u)
    _decay(v_prev, v_keep, out=v, tmp=tmp)
    if drive_t is not None:
        np.add(v, drive_t, out=v)
    else:
        np.add(v, u, out=v)
        np.add(v, bias, out=v)
    if clip_low:
        np.maximum(v, -V_MAX, out=v)
    np.greater(v, vth, out=s)
    np.copyto(v, 0, where=s)


def lif_steps(layer: LayerParams, a: np.ndarray, record: bool = True, *, backend: Backend = "auto"
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run one LIF population over a (T, B, n) int64 input; return u, v (int64) and s (bool).

    With record=False u and v come back as the final state only, shape (B, n). `backend`: see
    `resolve_backend`; "numba" runs the compiled kernel, "ufunc" the loop below. Its loop body is
    a fixed list of in-place ufuncs writing straight into the recorded arrays (no copies): this
    loop is where the simulator spends its time. With du = 4095 (no current memory, our LIF's
    mapping) u does not depend on its past, so it is computed for all steps at once.
    """
    if resolve_backend(backend) == "numba" and a.shape[0] > 0:
        return _lif_steps_compiled(layer, a, record)
    steps, shape = a.shape[0], a.shape[1:]
    vth = layer.vth << VTH_SHIFT
    u_keep = DECAY_UNITY - (layer.du + DS_OFFSET)  # 0 when du = 4095: u is this step's input only
    v_keep = DECAY_UNITY - (layer.dv + DM_OFFSET)
    a6 = np.left_shift(a, ACT_SHIFT)
    s_all = np.empty(a.shape, dtype=bool)
    v_all = np.empty(a.shape, dtype=np.int64) if record else np.empty((2,) + shape, dtype=np.int64)
    tmp = np.empty(shape, dtype=np.int64)
    if u_keep == 0:
        u_all = _wrap24(a6, out=a6)  # u_t = wrap(a_t << 6), every step at once
        drive = u_all + layer.effective_bias  # what v gains each step besides its decayed self
        u_rows = None
    else:
        u_all = np.empty(a.shape, dtype=np.int64) if record else np.empty((2,) + shape, dtype=np.int64)
        drive = None
        u_rows = u_all
    u_prev = np.zeros(shape, dtype=np.int64)
    v_prev = np.zeros(shape, dtype=np.int64)
    bias = layer.effective_bias
    # The lower saturation can be skipped when it provably never binds: v_prev >= -(2^23 - 1),
    # so its decayed value is >= -floor((2^23 - 1) keep / 4096), and the drive is known up front.
    lowest_decayed = -((V_MAX * v_keep) >> DECAY_SHIFT)
    clip_low = drive is None or (drive.size and int(drive.min()) + lowest_decayed < -V_MAX)
    for t in range(steps):
        r = t if record else t % 2
        u = None if u_rows is None else u_rows[r]
        _ufunc_step(u_prev, v_prev, a6[t], None if drive is None else drive[t], bias, vth, u_keep, v_keep, clip_low,
                    u, v_all[r], s_all[t], tmp)
        if u is not None:
            u_prev = u
        v_prev = v_all[r]
    if not record:
        return (u_all[-1] if u_rows is None else u_prev.copy()), v_prev.copy(), s_all
    return u_all, v_all, s_all


def _check_input(layers: Sequence[LayerParams], x: np.ndarray) -> np.ndarray:
    if not layers:
        raise ValueError("a chain needs at least one layer")
    for i in range(1, len(layers)):
        if layers[i].n_in != layers[i - 1].n_out:
            raise ValueError(f"layer {i} expects {layers[i].n_in} inputs but layer {i - 1} has "
                             f"{layers[i - 1].n_out} neurons")
    x = np.asarray(x)
    if x.dtype == bool:
        x = x.astype(np.int64)
    if not np.issubdtype(x.dtype, np.integer):
        raise ValueError(f"input must be integers (spikes or graded payloads), got dtype {x.dtype}")
    if x.ndim == 2:
        x = x[:, None, :]
    if x.ndim != 3 or x.shape[-1] != layers[0].n_in or x.shape[0] < 1:
        raise ValueError(f"input must have shape (T, n_in) or (T, B, n_in) with n_in={layers[0].n_in}, got {x.shape}")
    x = x.astype(np.int64)
    if layers[0].graded:
        if x.size and np.abs(x).max() >= GRADED_LIMIT:
            raise ValueError(f"graded input must satisfy |x| < 2^23 (24-bit payload), got {int(np.abs(x).max())}")
    elif x.size and (x.min() < 0 or x.max() > 1):
        raise ValueError("binary input must hold only 0 and 1 (set graded=True on the first layer for payloads)")
    return x


def run_chain(
    layers: Sequence[LayerParams], x: np.ndarray, *, delay: bool = True, record: bool = True, backend: Backend = "auto"
) -> ChainTrace:
    """Run a feed-forward chain Dense_0 -> LIF_0 -> Dense_1 -> LIF_1 ... on input x.

    x: (T, n_in) or (T, B, n_in) integers (0/1 unless the first layer is graded). delay=True
    reproduces Lava's one-step buffer in each Dense (layer l sees its input l+1 steps late);
    delay=False feeds every layer in the same step (the STRL micro-step alignment). The chain
    has no recurrence, so each Dense runs over all T steps in one matrix product and only the
    LIF recursion loops over time. `backend`: see `resolve_backend` (both give identical traces).
    Raises `FixedPointOverflowError` if |a| > 2^17 anywhere.
    """
    backend = resolve_backend(backend)
    inp = _check_input(layers, x)
    with one_blas_thread():
        return _run_chain(layers, inp, delay, record, backend)


def _run_chain(layers: Sequence[LayerParams], inp: np.ndarray, delay: bool, record: bool, backend: str) -> ChainTrace:
    small = inp.shape[1] * max(layer.n_out for layer in layers) <= SKEW_MAX_ELEMENTS
    if backend == "ufunc" and small and len(layers) > 1 and len({(layer.du, layer.dv) for layer in layers}) == 1:
        return _run_skewed(layers, inp, delay=delay, record=record)
    trace = ChainTrace(u=[], v=[], s=[])
    if backend == "numba":  # the Dense scaling, delay and overflow check run inside the compiled loop
        src: np.ndarray = inp
        for i, layer in enumerate(layers):
            u, v, s, a_max = _lif_compiled(layer, _dense_acc(layer, src), layer.weight_exp, delay)
            _check_limit(i, a_max)
            trace.u.append(u if record else u[-1].copy())
            trace.v.append(v if record else v[-1].copy())
            trace.s.append(s)
            src = s
        return trace
    for i, layer in enumerate(layers):
        a = _checked(i, dense_current(layer, inp))
        if delay:  # Dense sends last step's accumulation; step 0 sends the zero-initialised buffer
            a = np.concatenate([np.zeros_like(a[:1]), a[:-1]])
        u, v, s = lif_steps(layer, a, record=record, backend="ufunc")
        trace.u.append(u)
        trace.v.append(v)
        trace.s.append(s)
        inp = s.astype(np.int64)
    return trace


def _check_limit(i: int, a_max: int) -> None:
    if a_max > A_IN_LIMIT:
        raise FixedPointOverflowError(
            f"layer {i}: synaptic input |a| = {a_max} exceeds 2^17; u would move by more than "
            "its 24-bit range in one step (lower weight_exp or the weights)"
        )


def _checked(i: int, a: np.ndarray) -> np.ndarray:
    _check_limit(i, int(np.abs(a).max()) if a.size else 0)
    return a


SKEW_CHUNK = 128  # steps per chunk of the skewed schedule (one matrix product per layer and chunk)
# Below this many neurons x samples per layer a ufunc costs its call overhead, and merging layers
# pays (measured 1.2-1.4x at batch 1, 3 x 200 neurons); above it the merged arrays are slower.
SKEW_MAX_ELEMENTS = 1024


def _run_skewed(layers: Sequence[LayerParams], inp: np.ndarray, *, delay: bool, record: bool) -> ChainTrace:
    """`run_chain` for layers that share du and dv, with fewer ufunc calls per step.

    Time is cut into chunks of K steps and layer l runs chunk c - l while layer 0 runs chunk c,
    so one set of ufuncs on the concatenated neurons of all active layers advances every layer
    by a step. Layer l's input for its chunk is a matrix product over the spikes layer l - 1
    finished in earlier chunks (the chain is feed-forward, so they are known). The arithmetic
    per neuron is the one of `lif_steps`; only the schedule differs.
    """
    first, n_layers, K = layers[0], len(layers), SKEW_CHUNK
    steps, batch = inp.shape[0], inp.shape[1]
    n_chunks = -(-steps // K)
    inp = np.concatenate([inp, np.zeros((n_chunks * K - steps,) + inp.shape[1:], dtype=np.int64)])  # causal padding
    total = n_chunks * K
    offs = np.cumsum([0] + [layer.n_out for layer in layers])
    vth = np.concatenate([np.full(layer.n_out, layer.vth << VTH_SHIFT, dtype=np.int64) for layer in layers])
    bias = np.concatenate([layer.effective_bias for layer in layers])
    u_keep, v_keep = DECAY_UNITY - (first.du + DS_OFFSET), DECAY_UNITY - (first.dv + DM_OFFSET)
    out = {name: [np.empty((total, batch, layer.n_out), dtype=dt) for layer in layers]
           for name, dt in (("u", np.int64), ("v", np.int64), ("s", bool))}
    a0 = _checked(0, dense_current(first, inp))
    if delay:
        a0 = np.concatenate([np.zeros_like(a0[:1]), a0[:-1]])
    width = int(offs[-1])
    a6 = np.empty((K, batch, width), dtype=np.int64)
    u_buf, v_buf = np.empty((K, batch, width), dtype=np.int64), np.empty((K, batch, width), dtype=np.int64)
    s_buf = np.empty((K, batch, width), dtype=bool)
    u_prev, v_prev = np.zeros((batch, width), dtype=np.int64), np.zeros((batch, width), dtype=np.int64)
    tmp = np.empty((batch, width), dtype=np.int64)
    for g in range(n_chunks + n_layers - 1):
        lo, hi = max(0, g - n_chunks + 1), min(n_layers - 1, g)  # layers active in this chunk
        cols = slice(int(offs[lo]), int(offs[hi + 1]))
        for i in range(lo, hi + 1):
            rows, dst = slice((g - i) * K, (g - i + 1) * K), slice(int(offs[i]), int(offs[i + 1]))
            if i == 0:
                a = a0[rows]
            else:
                src = out["s"][i - 1]
                start = rows.start - 1 if delay else rows.start
                x = src[max(start, 0):start + K].astype(np.int64)
                if start < 0:  # the Dense buffer starts at zero
                    x = np.concatenate([np.zeros((1,) + src.shape[1:], dtype=np.int64), x])
                a = _checked(i, dense_current(layers[i], x))
            np.left_shift(a, ACT_SHIFT, out=a6[:, :, dst])
        a6c, uc, vc, sc = a6[:, :, cols], u_buf[:, :, cols], v_buf[:, :, cols], s_buf[:, :, cols]
        up, vp, tp, vth_c, bias_c = u_prev[:, cols], v_prev[:, cols], tmp[:, cols], vth[cols], bias[cols]
        if u_keep == 0:
            _wrap24(a6c, out=uc)
            drive = uc + bias_c
            clip_low = int(drive.min()) - ((V_MAX * v_keep) >> DECAY_SHIFT) < -V_MAX
        else:
            drive, clip_low = None, True
        for k in range(K):
            _ufunc_step(up, vp, a6c[k], None if drive is None else drive[k], bias_c, vth_c, u_keep, v_keep, clip_low,
                        uc[k] if drive is None else None, vc[k], sc[k], tp)
            if drive is None:
                up = uc[k]
            vp = vc[k]
        u_prev[:, cols], v_prev[:, cols] = uc[-1], vc[-1]
        for i in range(lo, hi + 1):
            rows, src = slice((g - i) * K, (g - i + 1) * K), slice(int(offs[i] - offs[lo]), int(offs[i + 1] - offs[lo]))
            for name, buf in (("u", uc), ("v", vc), ("s", sc)):
                out[name][i][rows] = buf[:, :, src]
    if not record:
        return ChainTrace(u=[u[steps - 1] for u in out["u"]], v=[v[steps - 1] for v in out["v"]],
                          s=[s[:steps] for s in out["s"]])
    return ChainTrace(u=[u[:steps] for u in out["u"]], v=[v[:steps] for v in out["v"]], s=[s[:steps] for s in out["s"]])


# --------------------------------------------------------------------------------------------
# Slow scalar reference: the same equations one neuron, one synapse and one step at a time, in
# Python ints, written to mirror lava-nc's source line by line rather than for speed.
# --------------------------------------------------------------------------------------------


def _ref_trunc_div(p: int) -> int:
    """sign(p) * (|p| >> 12) on a Python int."""
    return (1 if p > 0 else -1 if p < 0 else 0) * (abs(p) >> DECAY_SHIFT)


def _ref_lif_neuron(u: int, v: int, a: int, layer: LayerParams, j: int) -> tuple[int, int, bool]:
    u = _ref_trunc_div(u * (DECAY_UNITY - (layer.du + DS_OFFSET)))
    u += a << ACT_SHIFT
    if u > UV_HALF:
        u -= UV_WRAP
    elif u <= -UV_HALF:
        u += UV_WRAP
    bias = int(layer.bias_mant[j]) << int(layer.bias_exp[j])
    v = _ref_trunc_div(v * (DECAY_UNITY - (layer.dv + DM_OFFSET))) + u + bias
    v = max(-V_MAX, min(V_MAX, v))
    spiked = v > (layer.vth << VTH_SHIFT)
    return u, (0 if spiked else v), spiked


def _ref_dense(layer: LayerParams, x: Sequence[int]) -> list[int]:
    out = []
    for j in range(layer.n_out):
        acc = 0
        for i in range(layer.n_in):
            acc += int(layer.weights[j, i]) * int(x[i])
        e = layer.weight_exp
        out.append(acc << e if e > 0 else acc >> -e)
    return out


def reference_step(
    layers: Sequence[LayerParams], state: dict[str, list[list[int]]], x_t: Sequence[int], *, delay: bool = True
) -> dict[str, list[list[int]]]:
    """One step of a chain for one sample, scalar Python ints. Returns the new state.

    state: {"u": [[...] per layer], "v": ..., "s": [[0/1] per layer], "buf": [[a] per layer]}
    (start from `reference_state(layers)`); "buf" is each Dense's buffered sum (Lava's a_buff).
    Each Dense accumulates this step's input (x_t, or the spikes the layer below just sent);
    with delay=True its LIF receives the sum buffered at the previous step, exactly like Lava's
    Dense, which sends a_buff before it receives.
    """
    new: dict[str, list[list[int]]] = {"u": [], "v": [], "s": [], "buf": []}
    for i, layer in enumerate(layers):
        src = list(x_t) if i == 0 else new["s"][i - 1]  # this step's spikes of the layer below
        acc = _ref_dense(layer, src)
        a_in = state["buf"][i] if delay else acc
        us, vs, ss = [], [], []
        for j in range(layer.n_out):
            u, v, s = _ref_lif_neuron(state["u"][i][j], state["v"][i][j], a_in[j], layer, j)
            us.append(u)
            vs.append(v)
            ss.append(int(s))
        new["u"].append(us)
        new["v"].append(vs)
        new["s"].append(ss)
        new["buf"].append(acc)
    return new


def reference_state(layers: Sequence[LayerParams]) -> dict[str, list[list[int]]]:
    """All-zero state for `reference_step`."""
    zeros = [[0] * layer.n_out for layer in layers]
    return {k: [list(z) for z in zeros] for k in ("u", "v", "s", "buf")}


def reference_run(layers: Sequence[LayerParams], x: np.ndarray, *, delay: bool = True) -> ChainTrace:
    """`reference_step` over x of shape (T, n_in) (one sample); same output layout as run_chain."""
    state = reference_state(layers)
    rows: dict[str, list[list[list[int]]]] = {"u": [], "v": [], "s": []}
    for x_t in np.asarray(x).tolist():
        state = reference_step(layers, state, x_t, delay=delay)
        for k in rows:
            rows[k].append(state[k])
    def stack(k: str, i: int, dtype: type) -> np.ndarray:
        return np.array([step[i] for step in rows[k]], dtype=dtype)[:, None, :]
    n = len(layers)
    return ChainTrace(
        u=[stack("u", i, np.int64) for i in range(n)],
        v=[stack("v", i, np.int64) for i in range(n)],
        s=[stack("s", i, bool) for i in range(n)],
    )
