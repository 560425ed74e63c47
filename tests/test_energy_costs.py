"""energy.costs: the shipped profiles carry their sources' numbers (docs/energy.md) with units;
a contract every profile keeps (built in, or added as a TOML table without touching code);
declared capabilities; user profile files; refusals; pricing is counts x pJ x 1e-12."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from strl.energy.costs import (
    OP_KINDS,
    PJ_TO_J,
    CostProfile,
    ProfileError,
    builtin_profiles,
    load_profiles,
    op_counts,
    price,
    resolve,
)
from strl.energy.hooks import OpCounts

USER_TOML = """
schema_version = 1
[profiles.my-chip]
description = "a made-up chip"
kind = "neuromorphic"
host = "cmos45-int8"
assumptions = ["made up"]
[profiles.my-chip.ops]
ac = { pj = 2.0, unit = "pJ/op", source = "me" }
ac_attention = { host = true, unit = "host", source = "me" }
mac = { host = true, unit = "host", source = "me" }
add = { host = true, unit = "host", source = "me" }
nonlinear = { host = true, unit = "host", source = "me" }
neuron_update_active = { pj = 3.0, unit = "pJ/op", source = "me" }
neuron_update_inactive = { pj = 1.0, unit = "pJ/op", source = "me" }
spike = { pj = 0.5, unit = "pJ/op", source = "me" }
weight_read = { pj = 0.0, unit = "pJ/op", source = "me" }
"""
HOST_LINE = 'host = "cmos45-int8"\n'


def _check_contract(prof: CostProfile, profiles: dict[str, CostProfile]) -> None:
    """What every profile keeps: it prices every op kind the counter emits (on the chip or at a
    host that prices it), its capabilities agree with its ops, its host resolves, and it
    round-trips through to_dict/from_dict."""
    emitted = set(op_counts(OpCounts().totals()))  # the op kinds energy.hooks' totals turn into
    assert emitted == set(OP_KINDS) == set(prof.ops)
    host = profiles[prof.host] if prof.host else None
    for op in OP_KINDS:
        cost = host.ops[op] if prof.ops[op].host else prof.ops[op]
        assert cost.pj is not None and math.isfinite(cost.pj) and cost.unit and cost.source, (prof.name, op)
    assert prof.mac_on_chip == (not prof.ops["mac"].host)
    assert not prof.all_in or not prof.ops["weight_read"].pj  # all-in figures hold the memory
    if host is not None:
        assert host.mac_on_chip and host.host is None and not any(c.host for c in host.ops.values())
    assert CostProfile.from_dict(prof.name, json.loads(json.dumps(prof.to_dict()))) == prof
    priced = price(dict.fromkeys(OP_KINDS, 1000), prof, profiles)
    assert set(OP_KINDS) <= set(priced["breakdown"]) and 0 < priced["joules_total"] < math.inf
    assert (priced["joules_host"] > 0) == (host is not None)


@pytest.mark.parametrize("name", list(builtin_profiles()))
def test_every_shipped_profile_keeps_the_contract(name: str) -> None:
    profiles = builtin_profiles()
    _check_contract(profiles[name], profiles)


def test_capabilities_are_declared_in_the_shipped_file() -> None:
    """mac_on_chip and all_in are written in every table (the legacy reading from `kind` is for old files)."""
    text = (Path(__file__).resolve().parents[1] / "energy" / "data" / "profiles.toml").read_text()
    for name, prof in builtin_profiles().items():
        table = text.split(f"[profiles.{name}]\n", 1)[1].split("[profiles.", 1)[0]
        assert "mac_on_chip = " in table and "all_in = " in table, name
        # as priced today: CMOS runs its MACs and is compute only; Loihi and TrueNorth send MACs to the host, all-in
        assert (prof.mac_on_chip, prof.all_in) == ((True, False) if name.startswith("cmos") else (False, True))


# A profile added as data only: 45 nm CMOS at fp16, the bit width between the shipped fp32 and
# int8 profiles, from the same source (Horowitz, "Computing's energy problem", ISSCC 2014, fig.
# 1.1.9: 16-bit float add 0.4 pJ, 16-bit float multiply 1.1 pJ). Compute-only figures (all_in =
# false: the dataflow model charges weight reads by memory size at 16 bits); MACs on the profile
# itself (no host). The other rows follow the fp32 profile's assumptions.
FP16_TOML = """
schema_version = 1
[profiles.cmos45-fp16]
description = "45 nm CMOS, 16-bit float"
kind = "cmos"
mac_on_chip = true
all_in = false
weight_bits = 16
assumptions = ["a nonlinear element costs one fp16 MAC", "a LIF update is 1 MAC + 2 AC in fp16"]
[profiles.cmos45-fp16.ops]
ac = { pj = 0.4, unit = "pJ per fp16 add", source = "Horowitz, ISSCC 2014, fig. 1.1.9: 16-bit float add 0.4 pJ" }
ac_attention = { pj = 0.4, unit = "pJ per fp16 add", source = "Horowitz, ISSCC 2014: 16-bit float add 0.4 pJ" }
mac = { pj = 1.5, unit = "pJ per fp16 MAC", source = "Horowitz, ISSCC 2014: 16-bit float mult 1.1 pJ + add 0.4 pJ" }
add = { pj = 0.4, unit = "pJ per fp16 add", source = "Horowitz, ISSCC 2014: 16-bit float add 0.4 pJ" }
nonlinear = { pj = 1.5, unit = "pJ per element (one MAC)", source = "assumption on Horowitz, ISSCC 2014" }
neuron_update_active = { pj = 2.3, unit = "pJ per neuron per micro-step", source = "1 MAC + 2 AC (1.5 + 2 x 0.4)" }
neuron_update_inactive = { pj = 2.3, unit = "pJ per neuron per micro-step", source = "1 MAC + 2 AC (1.5 + 2 x 0.4)" }
spike = { pj = 0.0, unit = "pJ per spike", source = "not modelled (literature convention)" }
weight_read = { pj = 0.0, unit = "pJ per weight", source = "not modelled here; --dataflow prices reads by memory size" }
"""


def test_a_new_profile_is_one_toml_table(tmp_path: Path, trained_run: Path) -> None:
    """A profile added without touching code: it loads through --profile-file, keeps the contract,
    and `strl-energy report` prices a tiny checkpoint on it, everything on the profile itself,
    costing less than fp32 and more than int8 as Horowitz's figures say."""
    from strl.energy.cli import main

    f = tmp_path / "fp16.toml"
    f.write_text(FP16_TOML)
    profiles = load_profiles([f])
    _check_contract(profiles["cmos45-fp16"], profiles)
    out = tmp_path / "r.json"
    argv = ["report", str(trained_run / "best.pt"), "--profile-file", str(f), "--profile", "cmos45-fp16",
            "--profile", "cmos45-fp32", "--profile", "cmos45-int8", "--profile", "loihi", "--max-trajectories", "3",
            "--cache-dir", str(tmp_path / "cache"), "--format", "json", "-o", str(out)]
    assert main(argv) == 0
    r = json.loads(out.read_text())
    e = r["energy"]["cmos45-fp16"]
    assert e["joules_total"] > 0 and e["joules_host"] == 0  # no host: MACs, softmax and LayerNorm on the profile
    assert {b["where"] for b in e["breakdown"].values()} == {"cmos45-fp16"}
    assert e["joules_total"] == pytest.approx(sum(b["joules"] for b in e["breakdown"].values()))
    assert r["energy"]["cmos45-int8"]["joules_total"] < e["joules_total"] < r["energy"]["cmos45-fp32"]["joules_total"]
    assert r["energy"]["loihi"]["joules_host"] > 0  # beside it, Loihi still sends its MACs to the host
    dense = r["ann_baseline"]["dense_same_network"]["energy"]
    assert dense["cmos45-fp16"]["priced_on"] == "cmos45-fp16" and dense["loihi"]["priced_on"] == "cmos45-fp32"
    assert CostProfile.from_dict("cmos45-fp16", r["profiles"]["cmos45-fp16"]) == profiles["cmos45-fp16"]


def _graded_chip(graded: bool) -> str:
    """USER_TOML's chip with MACs priced on it (2.5 pJ) and graded spikes on or off: the same prices."""
    name = "graded-on" if graded else "graded-off"
    return (USER_TOML.replace("my-chip", name).replace('mac = { host = true, unit = "host", source = "me" }',
                                                      'mac = { pj = 2.5, unit = "pJ/op", source = "me" }')
            .replace(HOST_LINE, HOST_LINE + f"mac_on_chip = true\nweight_bits = 8\ngraded_spikes = {graded}\n".lower()))


def test_graded_spikes_moves_the_graded_layers_onto_the_chip(tmp_path: Path, trained_run: Path) -> None:
    """A declared capability, not a kind: on a chip with graded spikes the paper STRL's graded layers
    (real-valued input: W_O, W_1, the block sums, the head) are chip work, so the host keeps only the
    host layers' ACs; without, it keeps theirs too. Every other count and price is the same."""
    from strl.energy.cli import main

    f = tmp_path / "graded.toml"
    f.write_text(_graded_chip(True) + _graded_chip(False).replace("schema_version = 1\n", ""))
    profiles = load_profiles([f])
    assert profiles["graded-on"].graded_spikes and not profiles["graded-off"].graded_spikes
    out = tmp_path / "r.json"
    argv = ["report", str(trained_run / "best.pt"), "--profile-file", str(f), "--profile", "graded-on",
            "--profile", "graded-off", "--max-trajectories", "3", "--cache-dir", str(tmp_path / "cache"),
            "--dataflow", "none", "--format", "json", "-o", str(out)]
    assert main(argv) == 0
    r = json.loads(out.read_text())
    on, off = r["energy"]["graded-on"]["breakdown"], r["energy"]["graded-off"]["breakdown"]
    host_ac = {p: sum(la["ac"] for la in r["layers"] if la["kind"] in ("linear", "embedding") and la["placement"] in p)
               for p in (("host",), ("host", "graded"))}
    assert on["ac_host"]["count"] == host_ac[("host",)] < off["ac_host"]["count"] == host_ac[("host", "graded")]
    # the same ACs counted, placed differently; the chip completion (energy.pricing.chip_layers) adds each
    # chip's own: the host feeds fewer groups when the graded layers run on the chip
    done = {k: r["energy"][k]["chip_completion"] for k in ("graded-on", "graded-off")}
    extra = {k: d["fan_out_acs"] + d["host_to_chip_acs"] for k, d in done.items()}
    assert (on["ac"]["count"] + on["ac_host"]["count"] - extra["graded-on"]
            == off["ac"]["count"] + off["ac_host"]["count"] - extra["graded-off"])
    assert extra["graded-on"] < extra["graded-off"]
    assert r["energy"]["graded-on"]["joules_host"] < r["energy"]["graded-off"]["joules_host"]


def test_builtin_profiles_match_design_section_6() -> None:
    p = builtin_profiles()
    assert list(p) == ["cmos45-fp32", "cmos45-int8", "loihi", "truenorth"]
    pj = {name: {k: c.pj for k, c in prof.ops.items()} for name, prof in p.items()}
    assert (pj["cmos45-fp32"]["ac"], pj["cmos45-fp32"]["mac"]) == (0.9, 4.6)
    assert pj["cmos45-fp32"]["neuron_update_active"] == pytest.approx(4.6 + 2 * 0.9)  # 1 MAC + 2 AC
    assert (pj["cmos45-int8"]["ac"], pj["cmos45-int8"]["mac"],
            pj["cmos45-int8"]["weight_read"]) == (0.03, 0.23, 5.0 / 4)
    loihi = pj["loihi"]
    assert (loihi["ac"], loihi["neuron_update_active"], loihi["neuron_update_inactive"],
            loihi["spike"]) == (23.6, 81.0, 52.0, 1.7)
    # Merolla et al. 2014: the 26 pJ is all-in; the unsourced 2.3 pJ per hop counted routing twice
    assert (pj["truenorth"]["ac"], pj["truenorth"]["spike"]) == (26.0, 0.0)
    assert "pre-silicon" in p["loihi"].description and "46 pJ" in p["truenorth"].description
    for name in ("loihi", "truenorth"):  # MAC work is host work, never free
        assert p[name].host == "cmos45-fp32" and p[name].ops["mac"].host and p[name].ops["nonlinear"].host
    for prof in p.values():
        assert set(prof.ops) == set(OP_KINDS) and prof.assumptions
        assert all(c.unit and c.source for c in prof.ops.values())


def test_pricing_is_counts_times_pj_and_host_work_is_its_own_line() -> None:
    profiles = builtin_profiles()
    counts = {"ac": 1000, "mac": 10, "neuron_update_active": 3, "neuron_update_inactive": 2, "spike": 7}
    loihi = price(counts, profiles["loihi"], profiles)
    b = loihi["breakdown"]
    assert b["ac"]["joules"] == pytest.approx(1000 * 23.6e-12) and b["ac"]["where"] == "chip"
    assert b["mac"]["joules"] == pytest.approx(10 * 4.6e-12) and b["mac"]["where"] == "host (cmos45-fp32)"
    assert loihi["joules_host"] == pytest.approx(10 * 4.6e-12)
    assert loihi["joules_chip"] == pytest.approx((1000 * 23.6 + 3 * 81 + 2 * 52 + 7 * 1.7) * 1e-12)
    assert PJ_TO_J == 1e-12 and price({"ac": 1}, profiles["cmos45-fp32"],
                                      profiles)["joules_total"] == pytest.approx(0.9e-12)


def test_user_profile_file_adds_a_profile(tmp_path: Path) -> None:
    f = tmp_path / "mine.toml"
    f.write_text(USER_TOML)
    profiles = load_profiles([f])
    assert "my-chip" in profiles and profiles["my-chip"].origin == str(f)
    mine = profiles["my-chip"]  # written before the capability fields: read from its kind, as it priced then
    assert (mine.mac_on_chip, mine.all_in) == (False, True)
    _check_contract(mine, profiles)
    priced = price({"mac": 100, "ac": 1}, profiles["my-chip"], profiles)
    assert priced["joules_host"] == pytest.approx(100 * 0.23e-12) and priced["joules_chip"] == pytest.approx(2e-12)
    assert [p.name for p in resolve(["my-chip", "loihi"], profiles)] == ["my-chip", "loihi"]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("not = [toml", "not valid TOML"),
        ("schema_version = 2\n[profiles.x]\n", "schema_version"),
        (USER_TOML.replace('weight_read = { pj = 0.0, unit = "pJ/op", source = "me" }', ""), "missing"),
        (USER_TOML.replace("pj = 2.0", "pj = -2.0"), "pj must be"),
        (USER_TOML.replace('host = "cmos45-int8"', 'host = "nowhere"'), "unknown host"),
        (USER_TOML.replace('host = "cmos45-int8"\n', ""), "names no host"),
        (USER_TOML.replace("my-chip", "loihi"), "already defined"),
        (USER_TOML.replace('kind = "neuromorphic"', 'kind = "quantum"'), "kind must be"),
        # capabilities that contradict the ops or the host
        (USER_TOML.replace(HOST_LINE, HOST_LINE + "mac_on_chip = true\n"), "mac_on_chip = true but mac is host"),
        (USER_TOML.replace('mac = { host = true', 'mac = { pj = 1.0'), "mac_on_chip = false but mac is priced on"),
        (USER_TOML.replace("weight_read = { pj = 0.0", "weight_read = { pj = 5.0"), "charged twice"),
        (USER_TOML.replace(HOST_LINE, HOST_LINE + 'all_in = "yes"\n'), "all_in must be true or false"),
        (USER_TOML.replace('host = "cmos45-int8"', 'host = "loihi"'), "must run MACs itself"),
        (USER_TOML.replace(HOST_LINE, HOST_LINE + 'origin = "builtin"\n'), "come from the table name"),
        (USER_TOML.replace(HOST_LINE, HOST_LINE + "graded_spikes = true\n"), "needs mac_on_chip = true"),
    ],
)
def test_malformed_profiles_are_refused(tmp_path: Path, text: str, match: str) -> None:
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ProfileError, match=match):
        load_profiles([f])


def test_unknown_profile_and_missing_file_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match="unknown profile 'gpu'"):
        resolve(["gpu"], builtin_profiles())
    with pytest.raises(ProfileError, match="no such profile file"):
        load_profiles([tmp_path / "absent.toml"])


def test_memory_level_by_weight_bytes() -> None:
    """energy.dataflow: the smallest of Horowitz's 8 KB / 32 KB / 1 MB SRAM or DRAM that holds the
    weights, per 64-bit read scaled to the weight width."""
    from strl.energy.dataflow import memory_for, weight_reads

    m = memory_for(2048, 32)  # 8 KB exactly
    assert (m.level, m.weight_bytes, m.pj_per_read) == ("8 KB SRAM", 8192, 5.0)
    assert memory_for(2049, 32).level == "32 KB SRAM" and memory_for(2049, 32).pj_per_read == 10.0
    assert memory_for(30_000, 8).level == "32 KB SRAM" and memory_for(30_000, 8).pj_per_read == 2.5
    assert memory_for(300_000, 32).level == "DRAM" and memory_for(300_000, 32).pj_per_read == 650.0
    assert memory_for(200_000, 32).level == "1 MB SRAM"
    t = {"ac": 10, "ac_attention": 4, "mac": 7, "mac_attention": 2, "weight_reads_token_ac": 3,
         "weight_reads_token_mac": 5}
    assert (weight_reads(t, "per-op") == (6, 5) and weight_reads(t, "per-token") == (3, 5)
            and weight_reads(t, "none") == (0, 0))
    with pytest.raises(ValueError, match="unknown dataflow"):
        weight_reads(t, "magic")
