"""Loihi value ranges and fixed-point layout, defined once (docs/deploying.md).

Plain ints with no imports, so both interpreters load it: the main one and the Python 3.10,
torch-free Lava one (`export/loihi/lava/`). Every module of `export` that needs a Loihi limit imports it
from here. Read from lava-nc 0.10.0 (paths under `lava/`) and lava-dl 0.6.0 (`lava/lib/dl/`):
    lif     lava/proc/lif/models.py: AbstractPyLifModelFixed.__init__ and PyLifModelBitAcc
            (its docstring gives the field ranges; run_spk the arithmetic)
    dense   lava/proc/dense/process.py, models.py (PyDenseModelBitAcc)
    weights lava/utils/weightutils.py: SignMode, clip_weights, truncate_weights
    netx    lava/lib/dl/netx/hdf5.py: get_neuron_params
A value is "v units" when it is on the 24-bit membrane scale and "a units" when it is a Dense's
synaptic input (a moves u and v by a << ACT_SHIFT v units).
"""


__all__ = [
    "DECAY_SHIFT", "DECAY_UNITY", "DECAY_MAX", "DS_OFFSET", "DM_OFFSET", "DU_NO_MEMORY",
    "ACT_SHIFT", "VTH_SHIFT", "UV_BITS", "UV_HALF", "UV_WRAP", "V_MAX",
    "VTH_MAX", "BIAS_MANT_MIN", "BIAS_MANT_MAX", "BIAS_EXP_MIN", "BIAS_EXP_MAX",
    "A_IN_LIMIT",
    "WEIGHT_BITS", "NUM_WEIGHT_BITS_MIN", "WEIGHT_RANGE_MIXED", "WEIGHT_RANGE_EXCITATORY",
    "WEIGHT_RANGE_INHIBITORY", "MIXED_WEIGHT_MAX_EVEN", "WEIGHT_EXP_MIN", "WEIGHT_EXP_MAX",
    "GRADED_MESSAGE_BITS", "GRADED_LIMIT",
    "NETX_BIAS_EXP", "NETX_IDECAY_OFFSET",
]

# ---------------------------------------------------------------- LIF (lif: decay_shift, ...)
DECAY_SHIFT = 12  # decays are 12-bit fractions: a state keeps (4096 - d) / 4096 of itself per step
DECAY_UNITY = 1 << DECAY_SHIFT  # 4096: the decay factor 1 (lif: decay_unity)
DECAY_MAX = DECAY_UNITY - 1  # du and dv are 12-bit unsigned: 0..4095 (PyLifModelBitAcc docstring)
DS_OFFSET = 1  # added to du before the decay (lif: ds_offset, a 1-bit Loihi 1 register)
DM_OFFSET = 0  # added to dv before the decay (lif: dm_offset)
DU_NO_MEMORY = DECAY_UNITY - DS_OFFSET  # du = 4095: factor 4096 - (du + 1) = 0, u is this step's input only
ACT_SHIFT = 6  # synaptic input enters u as a << 6: one a unit is 64 v units (lif: act_shift)
VTH_SHIFT = 6  # spike when v > vth << 6 (lif: vth_shift)
UV_BITS = 24  # u and v are 24-bit state variables (lif: uv_bitwidth)
UV_HALF = 1 << (UV_BITS - 1)  # 2^23 (lif: max_uv_val): u > 2^23 wraps by -2^24, u <= -2^23 by +2^24
UV_WRAP = 1 << UV_BITS  # 2^24: the modulus of u's single wrap (lif: 2 * max_uv_val)
V_MAX = UV_HALF - 1  # v saturates at +-(2^23 - 1) v units (lif: pos/neg_voltage_limit)
VTH_MAX = (1 << 17) - 1  # vth mantissa: 17-bit unsigned, 0..131071 (PyLifModelBitAcc docstring)
BIAS_MANT_MIN, BIAS_MANT_MAX = -(1 << 12), (1 << 12) - 1  # bias_mant: 13-bit signed (docstring)
BIAS_EXP_MIN, BIAS_EXP_MAX = 0, 7  # bias_exp: 3-bit unsigned; v gains bias_mant << bias_exp per step

# Our run-time contract, derived from the two above: with |a| <= 2^17 (a units) per step, a << 6
# moves u by at most 2^23, one wrap keeps u in 24 bits and lava-nc's int32 arithmetic is exact.
A_IN_LIMIT = UV_HALF >> ACT_SHIFT  # 2^17

# ---------------------------------------------------------------- Dense weights (weights, dense)
WEIGHT_BITS = 8  # weight mantissas are 8-bit (clip_weights num_bits=8; truncate_weights max_num_weight_bits)
NUM_WEIGHT_BITS_MIN = 1  # num_weight_bits lies in 1..WEIGHT_BITS; 8 - num_weight_bits low bits are dropped
WEIGHT_RANGE_MIXED = (-(1 << WEIGHT_BITS), (1 << WEIGHT_BITS) - 1)  # [-256, 255] (clip_weights)
WEIGHT_RANGE_EXCITATORY = (0, (1 << WEIGHT_BITS) - 1)  # [0, 255]
WEIGHT_RANGE_INHIBITORY = (-(1 << WEIGHT_BITS) + 1, 0)  # [-255, 0]
MIXED_WEIGHT_MAX_EVEN = 254  # largest mixed 8-bit mantissa: mixed mode drops one more bit, weights are even
WEIGHT_EXP_MIN, WEIGHT_EXP_MAX = -8, 7  # Dense weight_exp: a 4-bit signed field (w_scale in dense/process.py)
GRADED_MESSAGE_BITS = 24  # num_message_bits of a Dense fed graded spikes (0 means binary spikes)
GRADED_LIMIT = 1 << (GRADED_MESSAGE_BITS - 1)  # graded payloads are 24-bit signed: |x| < 2^23

# ---------------------------------------------------------------- lava-dl netx (netx)
NETX_BIAS_EXP = 6  # get_neuron_params: 'bias_exp': 6 for every CUBA neuron it builds
NETX_IDECAY_OFFSET = 1  # get_neuron_params: 'du': iDecay - 1, so a file holds iDecay = du + 1
