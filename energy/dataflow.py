"""The memory and dataflow model (issue 14): weight reads, explicit and selectable, priced by the
size of the memory that holds the model's weights, the same on both sides of a comparison.

Dataflows (`strl-energy report --dataflow`):
    none       compute only: no weight reads (the convention of most SNN energy papers)
    per-op     every synaptic op (AC or MAC) fetches its weight: no reuse across the T_s micro-steps
    per-token  each token fetches the weights it needs once and reuses them over its micro-steps
               (a weight-stationary accelerator): for a spike token the rows of the inputs that
               spike in any micro-step, for a real token all d_in x d_out (energy.hooks counts both)
    profile    the profile's own `weight_read` price per synaptic op (the schema-1 behaviour)
A read costs what Horowitz (ISSCC 2014, fig. 1.1.9, 45 nm) gives for a 64-bit read of the
smallest memory holding every parameter of the model at the profile's weight width: 8 KB SRAM
10 pJ, 32 KB 20 pJ, 1 MB 100 pJ, beyond that DRAM 1.3 nJ (the low end of his 1.3-2.6 nJ), scaled
by weight bits / 64. Reads are CMOS work: on a CMOS profile every synaptic read is charged; on a
neuromorphic profile the chip's figures are all-in (memory inside), so only the host's MAC work
is charged reads, at the host profile's width. The ANN sides are priced with the same dataflow
(one pass: per-op and per-token agree there).
Memory organisations (`--memory`, both sides alike; the choice is printed in every report):
    monolithic  one SRAM (or DRAM) sized to hold every weight: the smallest level above (default)
    banked-32k  weights spread over 32 KB SRAM banks beside the processing elements: every read
                costs the 32 KB level (20 pJ per 64 bits; the 8 KB level's if the model fits it)
    banked-8k   the same with 8 KB banks (10 pJ per 64 bits)
    resident    weights held in PE-local storage (register files): a read costs one local access,
                priced as one MAC of the pricing profile (Chen, Emer, Sze, Eyeriss, ISCA 2016,
                fig. 5: a register-file access about 1x a MAC, a 100-500 KB buffer 6x, DRAM 200x)
Activation traffic (per-token and per-op alike; none under `none` and `profile`): every synaptic
layer and the attention core read their inputs per valid token and micro-step from a local
activation buffer, priced as Horowitz's 8 KB SRAM (10 pJ per 64 bits): a real value is one word
at the profile's width, a spike one bit (a bitmap); the attention core reads each query once and
k_j, v_j once per query that sees key j. Writes are not charged separately (each is read by its
consumer). On a neuromorphic profile only the host's reads are charged (spikes move inside the
chip's all-in figures).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from strl.energy.costs import CostProfile

__all__ = ["DATAFLOWS", "MEMORIES", "MEMORY_LEVELS", "DRAM_PJ_PER_64_BITS", "ACTIVATION_PJ_PER_BIT", "Memory",
           "memory_for", "weight_reads"]

DATAFLOWS = ("per-token", "per-op", "none", "profile")
MEMORIES = ("monolithic", "banked-32k", "banked-8k", "resident")
BANKS = {"banked-32k": 32 * 1024, "banked-8k": 8 * 1024}  # bank capacity in bytes
# (capacity in bytes, pJ per 64-bit read, name): Horowitz, ISSCC 2014, fig. 1.1.9 (45 nm, 0.9 V)
MEMORY_LEVELS: tuple[tuple[int, float, str], ...] = (
    (8 * 1024, 10.0, "8 KB SRAM"),
    (32 * 1024, 20.0, "32 KB SRAM"),
    (1024 * 1024, 100.0, "1 MB SRAM"),
)
DRAM_PJ_PER_64_BITS = 1300.0  # Horowitz 2014: DRAM 1.3-2.6 nJ per 64-bit read; the low end
ACTIVATION_PJ_PER_BIT = 10.0 / 64  # the activation buffer: Horowitz 2014's 8 KB SRAM, 10 pJ per 64-bit read


@dataclass(frozen=True)
class Memory:
    """Where a model's weights live on one profile, and what one weight read costs there."""

    level: str
    weight_bits: int
    weight_bytes: int
    pj_per_read: float
    organisation: str = "monolithic"

    def to_dict(self) -> dict[str, Any]:
        return {"level": self.level, "weight_bits": self.weight_bits, "weight_bytes": self.weight_bytes,
                "pj_per_read": self.pj_per_read, "organisation": self.organisation}


def memory_for(n_params: int, weight_bits: int, memory: str = "monolithic", local_pj: float | None = None) -> Memory:
    """Where n_params weights of weight_bits each live under a memory organisation (module doc):
    the smallest Horowitz level holding them all (monolithic), a bank's level (banked-*), or a
    local access of `local_pj` (resident: the pricing profile's MAC)."""
    if weight_bits < 1 or n_params < 0:
        raise ValueError(f"weight_bits must be >= 1 and n_params >= 0, got {weight_bits}, {n_params}")
    if memory not in MEMORIES:
        raise ValueError(f"unknown memory organisation {memory!r}; choose one of {', '.join(MEMORIES)}")
    size = (n_params * weight_bits + 7) // 8
    if memory == "resident":
        if local_pj is None:
            raise ValueError("resident weights need the local access price (the profile's MAC)")
        return Memory("PE-local (resident)", weight_bits, size, float(local_pj), memory)
    fits = min(size, BANKS.get(memory, size))  # a bank holds at most its capacity
    for capacity, pj64, name in MEMORY_LEVELS:
        if fits <= capacity:
            return Memory(name if memory == "monolithic" else f"{name} banks", weight_bits, size,
                          pj64 * weight_bits / 64, memory)
    return Memory("DRAM", weight_bits, size, DRAM_PJ_PER_64_BITS * weight_bits / 64, memory)


def weight_reads(totals: dict[str, Any], dataflow: str) -> tuple[int, int]:
    """(reads of AC work, reads of MAC work) of a model's counts under a dataflow (not "profile")."""
    if dataflow == "none":
        return 0, 0
    if dataflow == "per-op":
        return (int(totals["ac"]) - int(totals.get("ac_attention", 0)),
                int(totals["mac"]) - int(totals.get("mac_attention", 0)))
    if dataflow == "per-token":
        return int(totals["weight_reads_token_ac"]), int(totals["weight_reads_token_mac"])
    raise ValueError(f"unknown dataflow {dataflow!r}; choose one of {', '.join(DATAFLOWS)}")


def profile_width(profile: CostProfile, profiles: dict[str, CostProfile]) -> int:
    """The weight width a profile computes at (one whose MACs are host work: its host's)."""
    owner = profile if profile.mac_on_chip else profiles[profile.host]  # CostProfile guarantees the host
    if owner.weight_bits is None:
        raise ValueError(f"profile {owner.name!r} gives no weight_bits: the dataflow model cannot "
                         "price its weight reads")
    return owner.weight_bits
