"""Hardware cost profiles (shipped as data in `energy/data/profiles.toml`) and pricing.

A profile prices nine op kinds (OP_KINDS) in pJ per op, each with its unit and citation. The ops
a chip cannot run are marked `host = true` and priced at the profile named by `host` (CMOS),
reported as host work on their own line, never as zero. What a chip can do is declared by its
capability fields (CAPABILITIES), never inferred from its `kind`, which is a label only.
    energy_J = sum_k count_k * pJ_k * 1e-12
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

from strl.errors import StrlError

__all__ = ["CAPABILITIES", "OP_KINDS", "PJ_TO_J", "OpCost", "CostProfile", "ProfileError", "builtin_profiles",
           "load_profile_file", "load_profiles", "op_counts", "price", "resolve"]

PJ_TO_J = 1e-12  # joules per picojoule
OP_KINDS = ("ac", "ac_attention", "mac", "add", "nonlinear", "neuron_update_active", "neuron_update_inactive", "spike",
            "weight_read")
PROFILE_KINDS = ("cmos", "neuromorphic")  # labels for readers; nothing branches on them
CAPABILITIES = ("mac_on_chip", "all_in", "graded_spikes")
# A file written before the capability fields (issue 25) gave `kind` only; it reads as it priced then.
LEGACY_CAPABILITIES = {"cmos": {"mac_on_chip": True, "all_in": False, "graded_spikes": False},
                       "neuromorphic": {"mac_on_chip": False, "all_in": True, "graded_spikes": False}}
SCHEMA_VERSION = 1
# a profile that runs MACs itself but gives no weight_bits: its weights are 32-bit float words (the
# width of an fp32 datapath, as cmos45-fp32's), so the dataflow model can price their reads
DEFAULT_WEIGHT_BITS = 32


class ProfileError(StrlError, ValueError):
    """A malformed, unknown or clashing cost profile."""


# No op costs a millijoule (a 64-bit DRAM read is 1.3-2.6 nJ: Horowitz, ISSCC 2014); the bound keeps
# every total finite (1e9 pJ times 1e15 ops is 1e12 J), so a report is always valid JSON.
MAX_PJ = 1e9


@dataclass(frozen=True)
class OpCost:
    """The price of one op kind: `pj` per op, or `host` (priced at the host profile)."""

    pj: float | None
    unit: str
    source: str
    host: bool = False

    def __post_init__(self) -> None:
        if self.host == (self.pj is not None):
            raise ValueError("give either pj or host = true")
        if self.pj is not None and (isinstance(self.pj, bool) or not isinstance(self.pj, (int, float))
                                    or not math.isfinite(self.pj) or not 0 <= self.pj <= MAX_PJ):
            raise ValueError(f"pj must be a number in 0..{MAX_PJ:g} (pJ per op), got {self.pj!r}")
        if not self.unit or not self.source:
            raise ValueError("unit and source must be non-empty")


@dataclass(frozen=True)
class CostProfile:
    """One hardware's prices, with what it can do declared (energy.report and energy.dataflow read
    the capabilities; nothing reads `kind`):
        mac_on_chip  MAC work (real-valued input) runs on this profile itself: true for CMOS; false
                     for a chip whose MACs are host work, priced at the `host` profile (which must
                     run MACs itself); the ANN baselines are priced where MACs run
        all_in       the per-op figures include memory, routing and leakage (TrueNorth's 26 pJ per
                     synaptic event, Loihi's per-event figures): the dataflow model charges no
                     weight reads or activation traffic for the chip's own work; false for
                     compute-only figures (Horowitz's), whose reads and traffic are charged
        graded_spikes  its cores take integer-valued (graded) spikes (Loihi 2; not Loihi 1 or
                     TrueNorth, whose spikes are binary): the partition's graded layers (a synaptic
                     layer or sum with real-valued input, strl.graph) run on the chip, their reads and
                     traffic are chip work; false: they are host work. True needs mac_on_chip true
                     (the cores multiply a graded payload by its weights)
        weight_bits  the width weights are stored at (energy.dataflow prices their reads); a
                     profile with mac_on_chip false uses its host's
    """

    name: str
    description: str
    kind: str
    ops: dict[str, OpCost]
    assumptions: tuple[str, ...] = ()
    host: str | None = None
    origin: str = "builtin"
    weight_bits: int | None = None
    mac_on_chip: bool = True
    all_in: bool = False
    graded_spikes: bool = False

    def __post_init__(self) -> None:
        if self.kind not in PROFILE_KINDS:
            raise ValueError(f"kind must be one of {', '.join(PROFILE_KINDS)}, got {self.kind!r}")
        for cap in CAPABILITIES:
            if not isinstance(getattr(self, cap), bool):
                raise ValueError(f"{cap} must be true or false, got {getattr(self, cap)!r}")
        missing = [k for k in OP_KINDS if k not in self.ops]
        unknown = sorted(set(self.ops) - set(OP_KINDS))
        if missing or unknown:
            raise ValueError(f"ops missing {missing} / unknown {unknown}; "
                             f"a profile prices exactly {', '.join(OP_KINDS)}")
        on_host = [k for k, c in self.ops.items() if c.host]
        if on_host and not self.host:
            raise ValueError(f"ops {on_host} are host work but the profile names no host profile")
        if self.mac_on_chip == self.ops["mac"].host:
            raise ValueError(f"mac_on_chip = {str(self.mac_on_chip).lower()} but mac is "
                             f"{'host work' if self.ops['mac'].host else 'priced on the chip'}")
        if self.graded_spikes and not self.mac_on_chip:
            raise ValueError("graded_spikes = true (graded layers run on the chip) needs mac_on_chip = true: "
                             "its cores multiply the graded payloads")
        if self.all_in and self.ops["weight_read"].pj:
            raise ValueError(f"all_in = true (memory inside the per-op figures) but weight_read costs "
                             f"{self.ops['weight_read'].pj} pJ: it would be charged twice")

    @classmethod
    def from_dict(cls, name: str, d: dict[str, Any], origin: str = "builtin") -> "CostProfile":
        """A profile from a TOML table or from `to_dict`'s output (whose name and origin it checks)."""
        allowed = {"name", "origin", "description", "kind", "ops", "assumptions", "host", "weight_bits", *CAPABILITIES}
        unknown = sorted(set(d) - allowed)
        if unknown:
            raise ValueError(f"unknown keys {unknown}")
        if d.get("name", name) != name:
            raise ValueError(f"name {d['name']!r} differs from the table's {name!r}")
        if not isinstance(d.get("ops"), dict):
            raise ValueError("missing [ops] table")
        ops = {}
        for k, v in d["ops"].items():
            if not isinstance(v, dict) or set(v) - {"pj", "unit", "source", "host"}:
                raise ValueError(f"op {k!r} must be a table of pj or host, unit, source")
            if not isinstance(v.get("host", False), bool):
                raise ValueError(f"op {k!r}: host must be true or false, got {v['host']!r}")
            try:  # a user's table missing a field: the line names the op (issue 29)
                ops[k] = OpCost(v.get("pj"), str(v.get("unit", "")), str(v.get("source", "")), v.get("host", False))
            except ValueError as exc:
                raise ValueError(f"op {k!r}: {exc}") from None
        bits = d.get("weight_bits")
        if bits is not None and (isinstance(bits, bool) or not isinstance(bits, int) or not 1 <= bits <= 64):
            raise ValueError(f"weight_bits must be an integer in 1..64, got {bits!r}")
        if "kind" not in d:
            raise ValueError(f"missing kind (one of {', '.join(PROFILE_KINDS)})")
        kind = str(d.get("kind", ""))
        caps = {**LEGACY_CAPABILITIES.get(kind, {}), **{k: d[k] for k in CAPABILITIES if k in d}}
        assumptions = tuple(str(a) for a in d.get("assumptions", ()))
        if bits is None and caps.get("mac_on_chip", True):  # issue 29: the dataflow model needs a width
            bits = DEFAULT_WEIGHT_BITS
            assumptions += (f"weight_bits not given: weights stored as {bits}-bit words (a float datapath)",)
        return cls(name, str(d.get("description", "")), kind, ops, assumptions,
                   d.get("host"), str(d.get("origin", origin)), bits, **caps)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name, "description": self.description, "kind": self.kind, "host": self.host,
            "origin": self.origin,
            "weight_bits": self.weight_bits, "mac_on_chip": self.mac_on_chip, "all_in": self.all_in,
            "graded_spikes": self.graded_spikes,
            "assumptions": list(self.assumptions),
            "ops": {k: {"pj": c.pj, "host": c.host, "unit": c.unit, "source": c.source} for k, c in self.ops.items()},
        }


def _parse(text: str, origin: str) -> dict[str, CostProfile]:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ProfileError(f"{origin}: not valid TOML ({exc})") from None
    if doc.get("schema_version") != SCHEMA_VERSION:
        raise ProfileError(f"{origin}: schema_version must be {SCHEMA_VERSION}, got {doc.get('schema_version')!r}")
    if not isinstance(doc.get("profiles"), dict) or not doc["profiles"]:
        raise ProfileError(f"{origin}: no [profiles.NAME] tables")
    out = {}
    for name, body in doc["profiles"].items():
        try:
            if not isinstance(body, dict):
                raise ValueError("must be a table")
            if {"name", "origin"} & set(body):
                raise ValueError("name and origin come from the table name and the file, not from keys")
            out[name] = CostProfile.from_dict(name, body, origin)
        except ValueError as exc:
            raise ProfileError(f"{origin}: profile {name!r}: {exc}") from None
    return out


# The profile registry: energy/data/profiles.toml (built in) plus the users' --profile-file tables.
# To add one (no code to touch):
#   1. a [profiles.NAME] table (a user file; energy/data/profiles.toml only with verified figures):
#      description, kind (a label), mac_on_chip, all_in, graded_spikes, weight_bits, assumptions, host if any
#      op is host work;
#   2. a [profiles.NAME.ops] line for every OP_KINDS entry: pj with unit and source (the paper, the
#      table, and whether the figure is all-in or compute only), or host = true;
#   3. mac_on_chip = false needs mac = { host = true } and a host that runs MACs and prices every op;
#      all_in = true needs weight_read = 0 (the memory is inside the per-op figures); graded_spikes = true
#      needs mac_on_chip = true;
#   4. tests/test_energy_costs.py's contract tests pick up a built-in profile by themselves; a
#      built-in one also needs tests/test_energy_costs.py's table of its figures against their sources.
def builtin_profiles() -> dict[str, CostProfile]:
    """The shipped profiles: cmos45-fp32, cmos45-int8, loihi, truenorth."""
    text = resources.files("strl.energy").joinpath("data/profiles.toml").read_text(encoding="utf-8")
    return _parse(text, "energy/data/profiles.toml")


def load_profile_file(path: str | Path) -> dict[str, CostProfile]:
    path = Path(path)
    if not path.is_file():
        raise ProfileError(f"{path}: no such profile file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ProfileError(f"{path}: cannot read ({exc})") from None
    return _parse(text, str(path))


def load_profiles(files: list[str | Path] = ()) -> dict[str, CostProfile]:
    """Built-in profiles plus those of user files; clashing names and unknown hosts are refused."""
    profiles = builtin_profiles()
    for f in files:
        for name, prof in load_profile_file(f).items():
            if name in profiles:
                raise ProfileError(f"{f}: profile {name!r} is already defined ({profiles[name].origin})")
            profiles[name] = prof
    for prof in profiles.values():
        if prof.host is not None:
            host = profiles.get(prof.host)
            if host is None:
                raise ProfileError(f"profile {prof.name!r}: unknown host profile {prof.host!r}")
            if not host.mac_on_chip or any(c.host for c in host.ops.values()):
                raise ProfileError(f"profile {prof.name!r}: host profile {prof.host!r} must run MACs itself "
                                   "(mac_on_chip = true) and price every op")
    return profiles


def resolve(names: list[str] | None, profiles: dict[str, CostProfile]) -> list[CostProfile]:
    """Profiles by name (all when names is empty), refusing unknown ones."""
    if not names:
        return list(profiles.values())
    unknown = [n for n in names if n not in profiles]
    if unknown:
        raise ProfileError(f"unknown profile {unknown[0]!r}; choose from {', '.join(profiles)}")
    return [profiles[n] for n in dict.fromkeys(names)]


def op_counts(totals: dict[str, Any]) -> dict[str, int]:
    """Counts per OP_KIND from the totals of energy.hooks.OpCounts.totals() (plus ac/mac_attention)."""
    ac_att, mac_att = int(totals.get("ac_attention", 0)), int(totals.get("mac_attention", 0))
    synaptic = int(totals["ac"]) - ac_att + int(totals["mac"]) - mac_att
    return {
        "ac": int(totals["ac"]) - ac_att,
        "ac_attention": ac_att,
        "mac": int(totals["mac"]),
        "add": int(totals["adds"]),
        "nonlinear": int(totals["nonlinear"]),
        "neuron_update_active": int(totals["neuron_updates_active"]),
        "neuron_update_inactive": int(totals["neuron_updates"]) - int(totals["neuron_updates_active"]),
        "spike": int(totals["spikes"]),
        "weight_read": synaptic,
    }


def price(counts: dict[str, int], profile: CostProfile, profiles: dict[str, CostProfile],
          weight_read: tuple[int, float] | None = None, host_ac: int = 0,
          activation_read: tuple[int, float] | None = None) -> dict[str, Any]:
    """Joules per op kind, split into chip and host work: {op: {count, pj_per_op, joules, where}}.

    `weight_read` (reads, pJ each), from the dataflow model (energy.dataflow), replaces the
    profile's own weight_read line: CMOS work, on a profile with a host the host's. `host_ac`
    of the ACs are host work by the partition (strl.partition: the embedding's lookups, a
    graded layer's binary tokens): on a profile with a host they are priced at the host's AC,
    on their own line `ac_host`. `activation_read` (bits, pJ per bit) is the activation traffic
    of the dataflow model, CMOS work (a profile's host if it has one), on its own line."""
    host = profiles[profile.host] if profile.host else None
    breakdown = {}
    for op in OP_KINDS:
        cost = profile.ops[op]
        if cost.host and host is not None:  # CostProfile.__post_init__ guarantees a host name
            pj, where = host.ops[op].pj, f"host ({host.name})"
        else:
            pj, where = cost.pj, "chip" if host is not None else profile.name  # "chip" beside a host line
        n = int(counts.get(op, 0))
        if op == "ac":  # every breakdown has the line; on a CMOS profile all ACs are alike and it is empty
            moved = host_ac if host is not None else 0
            n -= moved
            on = host or profile
            breakdown["ac_host"] = {"count": moved, "pj_per_op": on.ops["ac"].pj,
                                    "joules": moved * float(on.ops["ac"].pj) * PJ_TO_J,
                                    "where": f"host ({host.name})" if host is not None else profile.name}
        if op == "weight_read" and weight_read is not None:
            n, pj = weight_read
            where = f"host ({host.name})" if host is not None else where
        breakdown[op] = {"count": n, "pj_per_op": pj, "joules": n * float(pj) * PJ_TO_J, "where": where}
    bits, pj_bit = activation_read or (0, 0.0)
    breakdown["activation_read"] = {"count": int(bits), "pj_per_op": pj_bit, "joules": bits * pj_bit * PJ_TO_J,
                                    "where": f"host ({host.name})" if host is not None else profile.name}
    chip = sum(b["joules"] for b in breakdown.values() if not b["where"].startswith("host"))
    on_host = sum(b["joules"] for b in breakdown.values() if b["where"].startswith("host"))
    return {"breakdown": breakdown, "joules_chip": chip, "joules_host": on_host, "joules_total": chip + on_host}
