"""Energy v3 (energy.pricing, energy.breakeven, energy.dataflow's memory organisations): the ANN
priced at its best (zero-skip, counted here with the test's own hooks), its own architecture
(a twin of another is refused unless allowed, and labelled), memory as a stated assumption on
both sides, repricing a saved report, and a break-even consistent with the measured ratio."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from strl.checkpoint import load_checkpoint
from strl.energy.breakeven import scale_spikes
from strl.energy.cli import main as energy_main
from strl.energy.costs import builtin_profiles
from strl.energy.dataflow import MEMORIES, memory_for
from strl.energy.pricing import Pricing, price_model
from strl.energy.report import EnergyReport, _legacy_ann, reprice, side_from_report
from strl.model import AttentionCore
from strl.sources import dataset_for
from strl.trajectories import iter_batches, model_inputs

TRAJ = 5


def _report(tmp_path: Path, model: Path, *args: str, name: str = "r.json") -> dict:
    out = tmp_path / name
    argv = ["report", str(model / "best.pt"), "--max-trajectories", str(TRAJ), "--cache-dir", str(tmp_path / "cache"),
            "--format", "json", "-o", str(out), "--force", *args]
    assert energy_main(argv) == 0
    return json.loads(out.read_text())


def _own_nonzero_macs(run: Path, cache: Path) -> tuple[int, int]:
    """(zero-skipped MACs of the Linear and Embedding layers, of the attention products) of a
    one-pass ANN checkpoint over the first TRAJ held-out trajectories, with this test's own hooks:
    a Linear costs d_out per non-zero input of a valid token, an Embedding one row per index, and
    Q K^T and P V one MAC per pair of non-zero operands (the attention weights of allowed pairs
    non-zero) over the valid queries."""
    ckpt = load_checkpoint(run / "best.pt")
    model = ckpt.build_model().eval()
    ds = dataset_for(ckpt, cache)
    traj = ds.split(ds.held_out)
    traj = traj.subset(np.arange(min(TRAJ, len(traj))))
    counts = {"syn": 0, "att": 0}
    mask: dict[str, torch.Tensor] = {}

    def valid(shape: torch.Size) -> torch.Tensor:
        m = mask["m"]
        return m.reshape((1,) * (len(shape) - 1 - m.dim()) + tuple(m.shape)).expand(shape[:-1])

    def linear_hook(mod: nn.Linear, args: tuple, out: torch.Tensor) -> None:
        x = args[0]
        counts["syn"] += int((x.ne(0) & valid(x.shape)[..., None]).sum()) * mod.out_features

    def embedding_hook(mod: nn.Embedding, args: tuple, out: torch.Tensor) -> None:
        idx = args[0]
        counts["syn"] += int(mask["m"].expand(idx.shape[-2:]).sum()) * mod.embedding_dim

    def attention_hook(mod: AttentionCore, args: tuple, out: torch.Tensor) -> None:
        q, k, v, allowed = args
        see = (allowed[:, 0] & mask["m"][:, :, None]).to(torch.float64)  # (B, S_q, S_k), valid queries
        qn, kn, vn = (t.ne(0).to(torch.float64).reshape(-1, *t.shape[-3:]) for t in (q, k, v))
        counts["att"] += int(torch.einsum("bij,tbic,tbjc->", see, qn, kn))  # q_c k_c both non-zero
        counts["att"] += int(torch.einsum("bij,tbjc->", see, vn))  # w_ij v_jc with v_jc non-zero

    hooks = []
    for mod in model.modules():
        if isinstance(mod, nn.Linear):
            hooks.append(mod.register_forward_hook(linear_hook))
        elif isinstance(mod, nn.Embedding):
            hooks.append(mod.register_forward_hook(embedding_hook))
        elif isinstance(mod, AttentionCore):
            hooks.append(mod.register_forward_hook(attention_hook))
    with torch.no_grad():
        for b in iter_batches(traj, ckpt.normalization, ckpt.model_config.n_actions, 64):
            mask["m"] = b["mask"]
            model(*model_inputs(b))
    for h in hooks:
        h.remove()
    return counts["syn"], counts["att"]


def test_zero_skip_prices_exactly_the_twins_nonzero_macs(tmp_path: Path, trained_run: Path,
                                                         trained_twin_run: Path) -> None:
    """The acceptance test: the trained twin's non-zero-input MACs, counted with the test's own
    hooks over the valid tokens of the split, are what `--baseline` prices under zero-skip (its
    weight reads: the synaptic ones), and dense pricing is the dense count beside it."""
    syn, att = _own_nonzero_macs(trained_twin_run, tmp_path / "cache")
    r = _report(tmp_path, trained_run, "--baseline", str(trained_twin_run / "best.pt"), "--dataflow", "per-op")
    base, dense = r["ann_baseline"]["checkpoint"], r["ann_baseline"]["checkpoint_dense"]
    assert base["pricing"] == "zero-skip" and dense["pricing"] == "dense" and base["same_architecture"]
    assert base["counts"]["mac"] == syn + att and base["counts"]["mac_nz_attention"] == att
    assert base["counts"]["mac_dense"] == dense["counts"]["mac"] > base["counts"]["mac"]  # the ReLUs' zeros
    e = base["energy"]["cmos45-fp32"]
    assert e["breakdown"]["mac"]["count"] == syn + att and e["breakdown"]["weight_read"]["count"] == syn
    assert e["joules_per_decision"] < dense["energy"]["cmos45-fp32"]["joules_per_decision"]
    assert r["pricing"] == {"dataflow": "per-op", "memory": "monolithic", "ann": "zero-skip"}
    r_dense = _report(tmp_path, trained_run, "--baseline", str(trained_twin_run / "best.pt"), "--ann-pricing",
                      "dense", name="dense.json")
    assert r_dense["ann_baseline"]["checkpoint"]["pricing"] == "dense" and r_dense["ann_baseline"]["checkpoint_dense"] \
        is None


def test_a_twin_of_another_architecture_is_refused_unless_allowed(tmp_path: Path, trained_sd_run: Path,
                                                                    trained_twin_run: Path, capsys) -> None:
    argv = ["report", str(trained_sd_run / "best.pt"), "--baseline", str(trained_twin_run / "best.pt"),
            "--max-trajectories", "2", "--cache-dir", str(tmp_path / "cache"), "--format", "json",
            "-o", str(tmp_path / "x.json")]
    assert energy_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--allow-other-twin" in err
    assert "strl/paper" in err and "strl/spike-driven" in err
    assert not (tmp_path / "x.json").exists()
    assert energy_main([*argv, "--allow-other-twin"]) == 0
    r = json.loads((tmp_path / "x.json").read_text())
    base = r["ann_baseline"]["checkpoint"]
    assert base["same_architecture"] is False and "another architecture" in base["description"]
    assert any("another architecture" in n for n in r["notes"])
    # the break-even's fair twin is then the model's own network, never the other architecture's
    assert {e["twin"] for by_df in r["breakeven"].values() for e in by_df.values()} == {"dense_same_network"}


def test_reprice_gives_the_same_report_and_memory_moves_both_sides(tmp_path: Path, trained_run: Path,
                                                                   trained_twin_run: Path) -> None:
    r = _report(tmp_path, trained_run, "--baseline", str(trained_twin_run / "best.pt"))
    profiles = builtin_profiles()
    chosen = list(profiles.values())
    again = reprice(r, profiles, chosen, Pricing()).to_dict()
    assert json.dumps(again, sort_keys=True) == json.dumps(r, sort_keys=True)
    banked = reprice(r, profiles, chosen, Pricing(memory="banked-8k")).to_dict()
    assert banked["dataflow"]["memory"]["cmos45-fp32"]["pj_per_read"] == 10.0 * 32 / 64  # 8 KB: 10 pJ per 64 bits
    for side in (banked["energy"]["cmos45-fp32"], banked["ann_baseline"]["checkpoint"]["energy"]["cmos45-fp32"]):
        assert side["breakdown"]["weight_read"]["pj_per_op"] == 5.0
    assert banked["pricing"]["memory"] == "banked-8k" and "banked-8k memory" in \
        banked["ann_baseline"]["checkpoint"]["energy"]["loihi"]["basis"]
    out = tmp_path / "re.json"
    assert energy_main(["reprice", str(tmp_path / "r.json"), "--memory", "resident", "--format", "json",
                        "-o", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["dataflow"]["memory"]["cmos45-int8"]["pj_per_read"] == profiles["cmos45-int8"].ops["mac"].pj
    none = reprice(r, profiles, chosen, Pricing(dataflow="none")).to_dict()
    assert none["ann_baseline"]["checkpoint"]["energy"]["loihi"]["basis"].startswith("not like for like")
    EnergyReport.from_dict(res)  # a valid report


def test_reprice_refuses_what_holds_no_counts(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"schema_version": 3, "layers": []}))
    assert energy_main(["reprice", str(bad), "--format", "json"]) == 2
    bad.write_text("{not json")
    assert energy_main(["reprice", str(bad), "--format", "json"]) == 2
    assert energy_main(["reprice", str(tmp_path / "absent.json")]) == 2


def test_breakeven_agrees_with_the_measured_ratio(tmp_path: Path, trained_run: Path, trained_twin_run: Path) -> None:
    """The rate lies above the break-even exactly when the ratio is above 1, and the spike-scaled
    pricing at the break-even costs the twin's joules (the model is linear in the spikes)."""
    r = _report(tmp_path, trained_run, "--baseline", str(trained_twin_run / "best.pt"))
    side = side_from_report(r)
    profiles = builtin_profiles()
    seen = 0
    for prof, by_df in r["breakeven"].items():
        for df, e in by_df.items():
            assert e["ratio"] == pytest.approx(e["joules_per_decision"] / e["twin_joules_per_decision"])
            if e["breakeven_firing_rate"] is None:
                assert e["ratio"] > 1 and e["spike_free_joules_per_decision"] >= e["twin_joules_per_decision"]
                continue
            seen += 1
            assert (e["firing_rate"] > e["breakeven_firing_rate"]) == (e["ratio"] > 1)
            s = e["breakeven_firing_rate"] / e["firing_rate"]
            at = price_model(scale_spikes(side, s), [profiles[prof]], profiles, Pricing(dataflow=df))
            assert at[prof]["joules_per_decision"] == pytest.approx(e["twin_joules_per_decision"], rel=1e-6)
    assert seen > 0
    budget = r["spike_budget"]
    assert 0 < budget["spikes_per_synapse_per_inference"] and budget["dampfhoffer_spikes_per_synapse"] == [0.15, 1.38]


def test_a_saved_twin_reports_zero_skip_counts_match_its_layers(tmp_path: Path, trained_twin_run: Path) -> None:
    """A schema-2 twin report (no `mac_nz`) is priced again from its layers' ac + mac_nnz: the
    same numbers the hooks count directly."""
    r = _report(tmp_path, trained_twin_run)
    ann = r["totals"]["ann_dense"]
    legacy = _legacy_ann(r["layers"], {k: v for k, v in ann.items() if not k.startswith("mac_nz")})
    assert (legacy["mac_nz"], legacy["mac_nz_attention"]) == (ann["mac_nz"], ann["mac_nz_attention"])
    zs = r["ann_baseline"]["zero_skip_same_network"]
    assert zs["pricing"] == "zero-skip" and zs["counts"]["mac"] == ann["mac_nz"] < ann["mac"]
    assert r["breakeven"] == {}  # an ANN has no firing rate to break even at


@pytest.mark.parametrize("memory", MEMORIES)
def test_memory_organisations(memory: str) -> None:
    big = 300_000  # 1.2 MB at 32 bit: DRAM when monolithic
    m = memory_for(big, 32, memory, local_pj=4.6)
    expected = {"monolithic": 650.0, "banked-32k": 10.0, "banked-8k": 5.0, "resident": 4.6}[memory]
    assert m.pj_per_read == expected and m.organisation == memory and m.weight_bytes == big * 4
    small = memory_for(1000, 32, memory, local_pj=4.6)  # 4 KB: fits an 8 KB level whatever the banks
    assert small.pj_per_read == (4.6 if memory == "resident" else 5.0)
    with pytest.raises(ValueError, match="unknown memory"):
        memory_for(1, 8, "cloud")


def test_qnn_profile_scales_horowitz_int8_by_bits() -> None:
    """A QNN's ops: multiply ~ K W (quadratic in bits), add ~ max(K, W) (linear); at 8 x 8 exactly
    the shipped int8 profile; reads at W bits."""
    from strl.energy.pricing import qnn_bits, qnn_profile

    int8 = builtin_profiles()["cmos45-int8"]
    same = qnn_profile(int8, 8, 8)
    assert {op: same.ops[op].pj for op in ("mac", "add", "ac", "weight_read", "nonlinear")} == pytest.approx(
        {op: int8.ops[op].pj for op in ("mac", "add", "ac", "weight_read", "nonlinear")})
    q = qnn_profile(int8, 3, 8)
    assert q.name == "cmos45-int8-a3w8" and q.weight_bits == 8 and q.mac_on_chip and not q.all_in
    assert q.ops["mac"].pj == pytest.approx(0.2 * 24 / 64 + 0.03) and q.ops["add"].pj == pytest.approx(0.03)
    assert qnn_profile(int8, 32, 32).ops["mac"].pj == pytest.approx(0.2 * 16 + 0.12)  # Horowitz int32: 3.1 + 0.1
    assert qnn_bits(type("C", (), {"act_bits": 3, "weight_bits": None})()) == (3, 32)
    from strl.energy.pricing import integer_datapath

    assert integer_datapath(int8) and not integer_datapath(builtin_profiles()["cmos45-fp32"])
    assert qnn_bits(type("C", (), {"act_bits": None, "weight_bits": None})()) is None


def test_chip_counts_are_completed_from_the_graph() -> None:
    """On a chip with a host the spike-driven stream's fan-out, the host's graded inputs and the
    chip's own adds follow the family's graph: block 0's o_proj feeds 4 later neuron groups through
    the membrane sums (mlp_lif 0, in_lif 1, mlp_lif 1, out_lif): 3 more sets of its ACs; the
    embedding's stream reaches 5 groups, one message per neuron update each; a CMOS profile keeps
    the counts as counted."""
    from strl.config import ModelConfig
    from strl.energy.pricing import chip_layers
    from strl.families import family_of

    cfg = ModelConfig(d_model=16, n_layers=2, n_heads=2, d_hidden=32, t_steps=2, variant="spike-driven")
    graph = family_of(cfg).layers(cfg)
    place = {la.name: la.place for la in graph}
    layers = [{"name": la.name, "kind": la.op, "placement": place[la.name], "ac": 10, "adds": 3,
               "neuron_updates": 100 if la.op == "lif" else 0} for la in graph]
    profiles = builtin_profiles()
    same, none = chip_layers(layers, graph, profiles["cmos45-fp32"])
    assert same == layers and none == {"fan_out_acs": 0, "host_to_chip_acs": 0, "chip_adds_inside": 0}
    out, done = chip_layers(layers, graph, profiles["loihi"])
    by = {la["name"]: la for la in out}
    assert by["blocks.0.o_proj"]["ac"] == 10 + 3 * 10
    assert by["blocks.1.fc2"]["ac"] == 10  # the last block's fc2 feeds out_lif only
    assert by["blocks.0.q_proj"]["ac"] == 10  # one group (q_lif)
    receivers = ("blocks.0.in_lif", "blocks.0.mlp_lif", "blocks.1.in_lif", "blocks.1.mlp_lif", "out_lif")
    assert all(by[g]["ac"] == 10 + 100 for g in receivers)
    assert by["blocks.0.attn_lif"]["ac"] == 10 + 100  # the host attention core's counts arrive as graded messages
    assert by["blocks.0.res1"]["adds"] == 0 and by["embed"]["adds"] == 3  # a chip sum's adds are inside its events
    assert done["host_to_chip_acs"] == 100 * (5 + 2)  # the embedding to 5 groups, each attention core to its attn_lif
