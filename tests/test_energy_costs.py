"""energy.costs: the shipped profiles carry DESIGN section 6's numbers with units and sources;
user profile files; refusals; pricing is counts x pJ x 1e-12."""

from __future__ import annotations

from pathlib import Path

import pytest

from energy.costs import OP_KINDS, PJ_TO_J, ProfileError, builtin_profiles, load_profiles, price, resolve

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


def test_builtin_profiles_match_design_section_6() -> None:
    p = builtin_profiles()
    assert list(p) == ["cmos45-fp32", "cmos45-int8", "loihi", "truenorth"]
    pj = {name: {k: c.pj for k, c in prof.ops.items()} for name, prof in p.items()}
    assert (pj["cmos45-fp32"]["ac"], pj["cmos45-fp32"]["mac"]) == (0.9, 4.6)
    assert pj["cmos45-fp32"]["neuron_update_active"] == pytest.approx(4.6 + 2 * 0.9)  # 1 MAC + 2 AC
    assert (pj["cmos45-int8"]["ac"], pj["cmos45-int8"]["mac"], pj["cmos45-int8"]["weight_read"]) == (0.03, 0.23, 5.0 / 4)
    loihi = pj["loihi"]
    assert (loihi["ac"], loihi["neuron_update_active"], loihi["neuron_update_inactive"], loihi["spike"]) == (23.6, 81.0, 52.0, 1.7)
    # DESIGN section 6: the 26 pJ is all-in; the unsourced 2.3 pJ per hop counted routing twice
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
    assert PJ_TO_J == 1e-12 and price({"ac": 1}, profiles["cmos45-fp32"], profiles)["joules_total"] == pytest.approx(0.9e-12)


def test_user_profile_file_adds_a_profile(tmp_path: Path) -> None:
    f = tmp_path / "mine.toml"
    f.write_text(USER_TOML)
    profiles = load_profiles([f])
    assert "my-chip" in profiles and profiles["my-chip"].origin == str(f)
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
    from energy.dataflow import memory_for, weight_reads

    m = memory_for(2048, 32)  # 8 KB exactly
    assert (m.level, m.weight_bytes, m.pj_per_read) == ("8 KB SRAM", 8192, 5.0)
    assert memory_for(2049, 32).level == "32 KB SRAM" and memory_for(2049, 32).pj_per_read == 10.0
    assert memory_for(30_000, 8).level == "32 KB SRAM" and memory_for(30_000, 8).pj_per_read == 2.5
    assert memory_for(300_000, 32).level == "DRAM" and memory_for(300_000, 32).pj_per_read == 650.0
    assert memory_for(200_000, 32).level == "1 MB SRAM"
    t = {"ac": 10, "ac_attention": 4, "mac": 7, "mac_attention": 2, "weight_reads_token_ac": 3, "weight_reads_token_mac": 5}
    assert weight_reads(t, "per-op") == (6, 5) and weight_reads(t, "per-token") == (3, 5) and weight_reads(t, "none") == (0, 0)
    with pytest.raises(ValueError, match="unknown dataflow"):
        weight_reads(t, "magic")
