"""`strl-energy report` on tiny STRL and DT checkpoints: every format parses, the energy equals
counts x costs recomputed here from the JSON, plots are PNGs, bad inputs exit 2 with one line."""

from __future__ import annotations

import io
import json
import re
import subprocess
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import pandas as pd
import pytest

from strl.config import TrainConfig, get_preset
from strl.data import MazeDataset
from strl.energy.cli import main
from strl.energy.render import render
from strl.energy.report import EnergyReport

OPS = ("ac", "ac_attention", "mac", "add", "nonlinear", "neuron_update_active", "neuron_update_inactive",
       "spike", "weight_read")


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory: pytest.TempPathFactory, dataset: MazeDataset) -> dict[str, Path]:
    from strl.train import train

    out = {}
    for kind in ("strl", "dt"):
        cfg = replace(get_preset("tiny").model, kind=kind, d_model=16, n_layers=2, n_heads=2, d_hidden=32, t_steps=2)
        run = tmp_path_factory.mktemp(f"energy-{kind}")
        tc = TrainConfig(epochs=1, batch_size=8, max_steps=2, rollouts=2, rollout_t_max=20)
        out[kind] = train(cfg, dataset.config, tc, run, dataset=dataset, progress=False, evaluate_at_end=False).best
    out["cache"] = tmp_path_factory.mktemp("energy-cache")
    return out


def _run(ckpts: dict[str, Path], *extra: str) -> list[str]:
    return ["report", str(ckpts["strl"]), "--max-trajectories", "5", "--cache-dir", str(ckpts["cache"]), *extra]


@pytest.fixture(scope="module")
def report_json(ckpts: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("energy-out") / "r.json"
    # the DT is another architecture than STRL's: allowed, and labelled
    assert main(_run(ckpts, "--baseline", str(ckpts["dt"]), "--allow-other-twin", "--format", "json",
                     "-o", str(out))) == 0
    return json.loads(out.read_text())


def test_json_has_the_issue_fields_and_round_trips(report_json: dict) -> None:
    keys = ("schema_version", "checkpoint", "split", "tokens", "trajectories", "layers", "totals", "energy",
            "ann_baseline", "uncounted")
    for key in keys:
        assert key in report_json, key
    assert report_json["split"] == "test" and report_json["trajectories"] == 5 and report_json["uncounted"] == []
    for layer in report_json["layers"]:
        assert {"name", "kind", "neurons", "spikes", "firing_rate", "ac", "mac", "nonlinear",
                "neuron_updates"} <= set(layer)
    for key in ("ac", "mac", "nonlinear", "neuron_updates", "spikes"):
        assert report_json["totals"][key] == sum(la[key] for la in report_json["layers"]), key
    for e in report_json["energy"].values():
        assert {"joules_per_decision", "joules_total", "breakdown"} <= set(e)
    assert report_json["ann_baseline"]["checkpoint"]["kind"] == "dt"
    assert report_json["ann_baseline"]["checkpoint"]["tokens"] == report_json["tokens"]
    assert EnergyReport.from_dict(report_json).to_dict() == report_json


def _pj(profiles: dict, name: str, op: str) -> float:
    cost = profiles[name]["ops"][op]
    return profiles[profiles[name]["host"]]["ops"][op]["pj"] if cost["host"] else cost["pj"]


# ISSCC 2014 fig. 1.1.9; DRAM 1.3 nJ
HOROWITZ_64BIT_READ_PJ = ((8 * 1024, 10.0), (32 * 1024, 20.0), (1024 * 1024, 100.0))


def _read_pj(params: int, bits: int) -> float:
    size = params * bits / 8
    return next((pj for cap, pj in HOROWITZ_64BIT_READ_PJ if size <= cap), 1300.0) * bits / 64


def _host_layer(layer: dict) -> bool:
    """The partition (strl.partition) as the tests state it: the embedding is host work, and so is
    every layer fed by a host op (o_proj, fc1, the projections of blocks after the first, the head)."""
    name = layer["name"]
    graded = name.endswith(("o_proj", "fc1")) or name == "head" or (name.startswith("blocks.")
                                                                    and not name.startswith("blocks.0.")
                                                                    and name.endswith(("q_proj", "k_proj", "v_proj")))
    return layer["kind"] in ("linear", "embedding") and (name.startswith("embed") or graded)


def _fed_by_host(layer: dict) -> bool:
    """The LIF groups the host feeds real values (the tests' statement of the paper STRL's graph): the
    encoder (the embedding), each o_lif and lif1 (o_proj, fc1), the q/k/v LIFs of blocks after the first."""
    name = layer["name"]
    later = name.startswith("blocks.") and not name.startswith("blocks.0.")
    return layer["kind"] == "lif" and (name == "encode" or name.endswith(("o_lif", "lif1"))
                                       or (later and name.endswith(("q_lif", "k_lif", "v_lif"))))


def _chip_completion(report: dict) -> tuple[int, int]:
    """(host-to-chip messages, chip adds inside the events) on a chip with a host: one message per
    neuron update of a group the host feeds; the adds (biases) of the chip's synaptic layers."""
    msgs = sum(la["neuron_updates"] for la in report["layers"] if _fed_by_host(la))
    adds = sum(la["adds"] for la in report["layers"] if la["kind"] == "linear" and not _host_layer(la))
    return msgs, adds


def _reads(report: dict, dataflow: str, cmos: bool) -> int:
    """Weight reads charged under a dataflow: CMOS-priced work only (a neuromorphic chip's ACs are all-in)."""
    total = 0
    for la in report["layers"]:
        if la["kind"] not in ("linear", "embedding") or dataflow == "none":
            continue
        ac, mac = ((la["weight_reads_token_ac"], la["weight_reads_token_mac"]) if dataflow == "per-token"
                   else (la["ac"], la["mac"]))
        total += ac + mac if cmos or _host_layer(la) else mac
    return total


def _check_energy(report_json: dict, dataflow: str) -> None:
    t, profiles, tokens = report_json["totals"], report_json["profiles"], report_json["tokens"]
    counts = {
        "ac": t["ac"] - t["ac_attention"], "ac_attention": t["ac_attention"], "mac": t["mac"], "add": t["adds"],
        "nonlinear": t["nonlinear"], "neuron_update_active": t["neuron_updates_active"],
        "neuron_update_inactive": t["neuron_updates"] - t["neuron_updates_active"], "spike": t["spikes"],
    }
    params = report_json["dataflow"]["parameters"]
    assert report_json["dataflow"]["name"] == dataflow
    assert set(report_json["energy"]) == {"cmos45-fp32", "cmos45-int8", "loihi", "truenorth"}
    bits = {"cmos45-fp32": 32, "cmos45-int8": 8}
    host_ac = sum(la["ac"] for la in report_json["layers"] if _host_layer(la))
    assert host_ac > 0
    for name, e in report_json["energy"].items():
        cmos = profiles[name]["kind"] == "cmos"
        width = bits[name if cmos else profiles[name]["host"]]
        reads = _reads(report_json, dataflow, cmos) * _read_pj(params, width)
        # activation traffic from an 8 KB SRAM (10 pJ per 64 bits): words of real inputs, bits of spikes;
        # on a neuromorphic profile only host work's (the attention core and the host-placed layers)
        moved = sum(la["act_values"] * width + la["act_bits"] for la in report_json["layers"]
                    if cmos or la["kind"] == "attention" or _host_layer(la)) if dataflow != "none" else 0
        reads += moved * 10 / 64
        here = dict(counts)
        if not cmos:  # energy.pricing.chip_layers: no fan-out in the paper STRL
            msgs, adds = _chip_completion(report_json)
            assert msgs > 0 and e["chip_completion"] == {"fan_out_acs": 0, "host_to_chip_acs": msgs,
                                                         "chip_adds_inside": adds}
            here["ac"], here["add"] = here["ac"] + msgs, here["add"] - adds
        # pJ -> J
        joules = (sum(here[op] * _pj(profiles, name, op) for op in OPS if op != "weight_read") + reads) / 1e12
        if not cmos:  # the partition's host ACs at the host's price instead of the chip's
            host = profiles[name]["host"]
            joules += host_ac * (profiles[host]["ops"]["ac"]["pj"] - profiles[name]["ops"]["ac"]["pj"]) / 1e12
            assert e["breakdown"]["ac_host"]["count"] == host_ac
        assert e["joules_total"] == pytest.approx(joules, rel=1e-12), name
        assert e["joules_per_decision"] == pytest.approx(joules / tokens, rel=1e-12)
        assert e["joules_per_trajectory"] == pytest.approx(joules / report_json["trajectories"], rel=1e-12)
        host = sum(b["joules"] for b in e["breakdown"].values() if b["where"].startswith("host"))
        assert e["joules_host"] == pytest.approx(host) and (host > 0) == (profiles[name]["kind"] == "neuromorphic")
    ann = report_json["ann_baseline"]["dense_same_network"]
    for name, e in ann["energy"].items():
        on = e["priced_on"]
        assert profiles[on]["kind"] == "cmos"
        c = ann["counts"]
        reads = 0 if dataflow == "none" else ((c["mac"] - c["mac_attention"]) * _read_pj(params, bits[on])
                                              + c["act_values"] * bits[on] * 10 / 64)
        joules = (c["mac"] * _pj(profiles, on, "mac") + c["add"] * _pj(profiles, on, "add")
                  + c["nonlinear"] * _pj(profiles, on, "nonlinear") + reads) / 1e12
        assert e["joules_total"] == pytest.approx(joules, rel=1e-12)
        assert e["model_over_ann"] == pytest.approx(
            report_json["energy"][name]["joules_per_decision"] / e["joules_per_decision"])


def test_energy_is_counts_times_costs_recomputed_independently(report_json: dict) -> None:
    """The default dataflow (per-token reuse, memory level by the model's weight bytes), rebuilt here."""
    _check_energy(report_json, "per-token")
    t = report_json["totals"]
    assert 0 < t["weight_reads_token_ac"] < t["ac"] - t["ac_attention"]  # reuse over the micro-steps saves reads


@pytest.mark.parametrize("dataflow", ["per-op", "none"])
def test_other_dataflows_recomputed_independently(ckpts: dict[str, Path], tmp_path: Path, dataflow: str) -> None:
    out = tmp_path / "r.json"
    assert main(_run(ckpts, "--dataflow", dataflow, "--format", "json", "-o", str(out))) == 0
    _check_energy(json.loads(out.read_text()), dataflow)


def test_dataflow_profile_keeps_each_profiles_own_read_price(ckpts: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    assert main(_run(ckpts, "--dataflow", "profile", "--format", "json", "-o", str(out))) == 0
    rep = json.loads(out.read_text())
    t = rep["totals"]
    e = rep["energy"]["cmos45-int8"]["breakdown"]["weight_read"]
    assert e["count"] == t["ac"] - t["ac_attention"] + t["mac"] - t["mac_attention"] and e["pj_per_op"] == 1.25


def test_every_format_parses_and_plots_are_pngs(ckpts: dict[str, Path], report_json: dict, tmp_path: Path) -> None:
    out = tmp_path / "r.txt"
    args = _run(ckpts, "--format", "table", "-o", str(out), "--profile", "loihi", "--profile", "cmos45-fp32",
                "--plots", str(tmp_path / "plots"))
    assert main(args) == 0
    table = out.read_text()
    assert "total" in table and "loihi" in table and "host (cmos45-fp32)" in table and "truenorth" not in table
    for name in ("firing_rate.png", "energy_per_decision.png", "op_breakdown.png"):
        data = (tmp_path / "plots" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
    saved = EnergyReport.from_dict(report_json)  # the other formats render the saved JSON
    frame = pd.read_csv(io.StringIO(render(saved, "csv")))
    assert frame["name"].iloc[-1] == "total" and {"J_loihi", "J_cmos45-fp32", "ac", "mac"} <= set(frame.columns)
    assert len(frame) == len(report_json["layers"]) + 1 and frame["ac"].iloc[-1] == report_json["totals"]["ac"]
    md = render(saved, "md")
    assert "| name | kind |" in md and "|---|" in md and "| profile |" in md
    page = render(saved, "html")
    # layers, energy, op kinds, literature, break-even
    assert page.startswith("<!DOCTYPE html>") and page.count("<table") == 5


def test_dt_checkpoint_is_all_mac_but_its_lookups(ckpts: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["report", str(ckpts["dt"]), "--max-trajectories", "3", "--cache-dir", str(ckpts["cache"]),
                 "--format", "json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["kind"] == "dt" and r["totals"]["spikes"] == 0 and r["uncounted"] == []
    assert r["totals"]["ac"] == sum(la["ac"] for la in r["layers"] if la["kind"] == "embedding")


def _one_line_error(capsys: pytest.CaptureFixture[str], rc: int, match: str) -> None:
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and match in err, err


def test_bad_inputs_exit_2_with_one_line(ckpts: dict[str, Path], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    _one_line_error(capsys, main(["report", str(junk)]), "not a strl checkpoint")
    _one_line_error(capsys, main(["report", str(tmp_path / "absent.pt")]), "no such file")
    _one_line_error(capsys, main(_run(ckpts, "--profile", "gpu")), "unknown profile 'gpu'")
    bad = tmp_path / "bad.toml"
    bad.write_text("schema_version = 1\n[profiles.x]\nkind = 'cmos'\n")
    _one_line_error(capsys, main(_run(ckpts, "--profile-file", str(bad))), "missing [ops]")
    with pytest.raises(SystemExit) as exc:  # argparse: usage error, one line, exit 2
        main(["report"])
    _one_line_error(capsys, int(exc.value.code), "required: checkpoint")


def test_installed_command_end_to_end(ckpts: dict[str, Path]) -> None:
    exe = Path(sys.executable).with_name("strl-energy")
    done = subprocess.run([str(exe), *_run(ckpts, "--format", "json", "--profile", "truenorth")],
                          capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["energy"]["truenorth"]["joules_per_decision"] > 0


@pytest.mark.parametrize("kind", ["strl", "dt"])
def test_counts_do_not_depend_on_the_batch_size(ckpts: dict[str, Path], tmp_path: Path, kind: str) -> None:
    """`--batch-size 1` and `--batch-size 64` count the same split identically (binary or real is
    decided per token, issue 14; a length-1 trajectory, which the maze splits do not hold, is the
    case of test_energy_hooks' batch-equals-sum test)."""
    out = {}
    for b in (1, 64):
        path = tmp_path / f"{kind}-{b}.json"
        assert main(["report", str(ckpts[kind]), "--max-trajectories", "40", "--cache-dir", str(ckpts["cache"]),
                     "--batch-size", str(b),
                     "--format", "json", "-o", str(path)]) == 0
        out[b] = json.loads(path.read_text())
    assert out[1]["totals"] == out[64]["totals"]
    assert [la | {"calls": 0} for la in out[1]["layers"]] == [la | {"calls": 0} for la in out[64]["layers"]]


def test_table_never_cuts_a_layer_name(report_json: dict, ckpts: dict[str, Path], tmp_path: Path) -> None:
    """Issue 14: `blocks.0.att…` for q, k, v and o alike told a reader nothing; names stay whole."""
    out = tmp_path / "t.txt"
    assert main(_run(ckpts, "--baseline", str(ckpts["dt"]), "--allow-other-twin", "--format", "table",
                     "-o", str(out))) == 0
    text = out.read_text()
    assert "…" not in text
    for layer in report_json["layers"]:
        assert layer["name"] in text, layer["name"]
    # a table far wider than the console (the paper-size model on every profile): still whole
    from strl.energy.render import _rich

    names = [f"blocks.{i}.attn.{p}_proj" for i in range(6) for p in "qkvo"]
    rows = [{"name": n, "kind": "linear", **{f"J_profile_{j}": 123456789.123 * (k + 1) for j in range(24)}} for k,
            n in enumerate(names)]
    wide = _rich("wide", rows)
    assert "…" not in wide and all(n in wide for n in names)


def test_report_fits_100_columns_with_every_layer_name_whole(report_json: dict, ckpts: dict[str, Path],
                                                            monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 28: at COLUMNS=100 `strl-energy report CKPT` prints no line longer than 100 characters,
    and each layer's name stands whole in the first cell of its row in every part of the split
    per-layer table; the per-layer count of neurons is named for what it is (neurons x tokens), and
    the progress bars for what they count (the model, the baseline)."""
    monkeypatch.setenv("COLUMNS", "100")
    monkeypatch.setenv("STRL_PROGRESS_EVERY", "0")  # the bars' lines at every update (the counting takes a second)
    assert main(_run(ckpts, "--baseline", str(ckpts["dt"]), "--allow-other-twin")) == 0
    captured = capsys.readouterr()
    text = captured.out
    lines = text.splitlines()
    assert max(len(line) for line in lines) <= 100, max(lines, key=len)
    # the two counting bars (stderr not a terminal: lines) say what each counts
    bars = {line.split(":")[0] for line in captured.err.splitlines() if line.startswith("counting")}
    assert bars == {"counting model (strl)", "counting baseline (dt)"}, captured.err
    names = [la["name"] for la in report_json["layers"]] + ["total"]
    tables = re.findall(r"^┏.*?^└", text, re.S | re.M)  # each table (each part of a split one)
    parts = [t for t in tables if re.search(r"^┃ name ", t, re.M)]  # the per-layer ones: led by the layer's name
    assert len(parts) >= 2, "the per-layer table is wider than 100 columns: split, not folded"
    for part in parts:
        assert [line.split("│")[1].strip() for line in part.splitlines() if line.startswith("│")] == names
    assert "neurons_x_tokens" in text


def test_literature_convention_beside_the_honest_count(report_json: dict) -> None:
    """Issue 14: the SNN papers' E = E_MAC FLOPs(first layer) + E_AC SOPs(rest), recomputed here from
    the report's own layers, with its formula and citation, next to the honest count."""
    lit = report_json["literature"]
    assert "Spikformer" in lit["citation"] and "E_MAC" in lit["formula"]
    syn = [la for la in report_json["layers"] if la["kind"] in ("linear", "embedding", "attention")]
    first = sum(la["dense"] for la in syn if la["name"].startswith("embed"))
    sops = sum(la["ac"] + la["mac_nnz"] for la in syn if not la["name"].startswith("embed"))
    assert lit["first_layer_flops"] == first and lit["sops"] == sops and first > 0 and sops > 0
    tokens = report_json["tokens"]
    assert lit["joules_per_decision"] == pytest.approx((4.6 * first + 0.9 * sops) * 1e-12 / tokens)
    ann = report_json["totals"]["ann_dense"]["mac"]
    assert lit["ann_joules_per_decision"] == pytest.approx(4.6e-12 * ann / tokens)
    base = report_json["ann_baseline"]["checkpoint"]
    assert lit["baseline_joules_per_decision"] == pytest.approx(4.6e-12 * base["counts"]["mac_dense"] / base["tokens"])
    assert report_json["schema_version"] == 3 and report_json["policy"]["label"] == "STRL"
    assert base["policy"]["label"] == "DT"


def test_failed_plots_leave_no_empty_folder(tmp_path, monkeypatch) -> None:
    """write_plots removes the folders it made when a plot cannot be written (a full disk)."""
    from strl.energy import plots

    def full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(plots, "plot_firing_rates", full)
    with pytest.raises(OSError, match="No space"):
        plots.write_plots(None, tmp_path / "a" / "b")  # the report is never read: the first plot fails
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "kept").mkdir()
    with pytest.raises(OSError):
        plots.write_plots(None, tmp_path / "kept" / "new")
    assert [p.name for p in tmp_path.iterdir()] == ["kept"] and not list((tmp_path / "kept").iterdir())


# a committed report of schema 3 (an ANN twin's, priced on the four built-in profiles): strl-energy
# reprice reads it back as a user would hand it over
SAVED = Path(__file__).resolve().parents[1] / "reports" / "results" / "qnn-walls" / "seed0" / "energy.json"


def _deep(d: dict) -> None:
    d["uncounted"] = json.loads("[" * 30 + "]" * 30)


def _set_in(path: str, value: object) -> Callable[[dict], None]:
    def edit(d: dict) -> None:
        *head, last = path.split(".")
        for k in head:
            d = d[int(k)] if isinstance(d, list) else d[k]
        d[last] = value
    return edit


@pytest.mark.parametrize(("edit", "says"), [
    (_deep, r"nested 31 deep \(at most 24\)"),
    (_set_in("tokens", "many"), r": tokens: a string where a whole number belongs"),
    (_set_in("layers.3.ac", None), r": layers\[3\]\.ac: null where a whole number belongs"),
    (_set_in("model.d_model", -3), r": model\.d_model: -3: not a whole number from 1"),
    (_set_in("totals.ann_dense", [1, 2]), r": totals\.ann_dense: a list where an object belongs"),
    (_set_in("schema_version", 1), r": schema_version: 1: not 2 or 3"),
    (_set_in("model.bogus", 1), r": model: not a model's config"),
    (lambda d: d["dataflow"].pop("parameters"), r": dataflow\.parameters: missing"),
])
def test_reprice_refuses_a_hand_edited_report_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                          edit: Callable[[dict], None], says: str) -> None:
    d = json.loads(SAVED.read_text())
    edit(d)
    bad, out = tmp_path / "energy.json", tmp_path / "again.json"
    bad.write_text(json.dumps(d))
    rc = main(["reprice", str(bad), "-o", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert err.startswith(f"strl-energy: error: {bad}") and re.search(says, err), err
    assert not out.exists()


def test_reprice_reads_the_unedited_report(tmp_path: Path) -> None:
    """The same file as the refusals above, unedited, prices again (what the edits break is theirs)."""
    out = tmp_path / "again.json"
    assert main(["reprice", str(SAVED), "--format", "json", "-o", str(out)]) == 0
    again = json.loads(out.read_text())
    assert again["tokens"] == json.loads(SAVED.read_text())["tokens"] and set(again["energy"]) >= {"loihi"}


def test_library_readers_check_the_report(tmp_path: Path) -> None:
    """`reprice` and `side_from_report` called as a library check the dict too (one line, the field)."""
    from strl.energy.costs import load_profiles
    from strl.energy.pricing import Pricing
    from strl.energy.report import reprice, side_from_report
    from strl.errors import DataError

    d = json.loads(SAVED.read_text())
    d["totals"]["ann_dense"]["mac"] = "lots"
    profiles = load_profiles()
    with pytest.raises(DataError, match=r"^mine\.json: totals\.ann_dense\.mac: a string where a whole number"):
        reprice(d, profiles, [profiles["loihi"]], Pricing(), label="mine.json")
    with pytest.raises(DataError, match=r"^energy report: totals\.ann_dense\.mac"):
        side_from_report(d)
