"""The activity-regularisation study (issue 27): the spike-driven STRL with walls observed, trained at
T_s 1, 2 and 4 under each activity penalty (`TrainConfig.spike_penalty`, strl/activity.py: lambda x the
LIFs' firing rate added to the loss; 0 the unpenalised reference, trained in the same folder), each
point priced against its strongest fair twin. Rows whose model learns each LIF layer's leak and threshold
(`ModelConfig.lif_learn`, strl/lif.py: PLIF's alpha = sigmoid(w) and a threshold parameter) are points of
their own beside the fixed-neuron ones at the same (T_s, penalty): `learn_lines` compares the two.

The strongest fair twin of a point, per profile and memory organisation: the cheaper of the spike-driven
STRL's own ANN twin (`strl.reports.tables.twin_info`: `ann-sd-walls`, each LIF a ReLU, one pass) and its
equal-bit QNN twin at the point's T_s (`strl.reports.tables.qnn_twin_of`: that twin's row at K = ceil(log2(T_s + 1))
bit activations, here with 8-bit weights, strl/quant.py: `qnn-sd-walls-a1`, `-a2`, `qnn-sd-walls`), each
priced as an ANN at its best (zero-skip: no MAC and no weight row for an exact-zero input; a QNN at its
own widths on every column). Both sides are the committed reports' counts priced again in memory
(`strl.reports.repricing.repriced`, per-token dataflow) under every memory organisation
(energy.dataflow.MEMORIES), both alike; the headline, the Pareto figures and the break-even use
`HEADLINE_MEMORY`. A point's figures are its seeds' mean (each seed against the twin's mean over its
seeds), as in reports/breakeven_study.py.

The target (`TARGET`): a spiking policy at <= 0.5x its strongest fair twin's joules per decision on
cmos45-int8 and on Loihi (same memory terms), with closed-loop success within 3 points of that twin's
(`meets`). Where a point misses, energy.breakeven gives what it would need: the firing rate at which
F + s V = 0.5 E_twin (its linear spike model: the spike-driven joules V scale with the rate, the
spike-free F stay) and the T_s at which it would cost 0.5 E_twin at its measured rate.

`strl-reproduce render` of a folder holding the study's rows writes this section (`SECTION`), its
figures and `study.json` (`study_numbers`: every number of the section) from the same code.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import pandas as pd

from strl.energy.breakeven import breakeven
from strl.energy.dataflow import MEMORIES
from strl.energy.pricing import Pricing
from strl.energy.report import side_from_report
from strl.files import write_json
from strl.reports.breakeven_study import twin_priced
from strl.reports.repricing import report_profiles, repriced
from strl.reports.results import Results
from strl.reports.sections import Section, figure, label_points, md
from strl.reports.tables import mean_std, qnn_twin_of, twin_info

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = ["TARGET", "HEADLINE_MEMORY", "DATAFLOW", "STUDY_JSON", "study_rows", "point_of", "candidate_twins",
           "fair_twins", "meets", "points", "twin_points", "pareto_points", "verdict", "weaker_twin_lines",
           "study_numbers", "points_table", "plot_pareto", "summary_lines", "learn_lines", "learn_of", "SECTION"]

TARGET = {"over_twin": 0.5, "success_points": 3.0, "profiles": ("cmos45-int8", "loihi")}
HEADLINE_MEMORY = "monolithic"  # the grid reports' own memory organisation
DATAFLOW = "per-token"  # the grid reports' dataflow
ANN = "zero-skip"  # every twin at its best
STUDY_JSON = "study.json"


def _spec(results: Results, model: str) -> dict:
    return results.grid["models"].get(model, {})


def _is_study_row(spec: dict) -> bool:
    return (spec.get("kind") == "spike-driven" and spec.get("obs") == "xy+walls" and spec.get("attention") == "causal"
            and "spike_penalty" in (spec.get("train") or {}))


def point_of(results: Results, model: str) -> tuple[int, float]:
    """(T_s, spike penalty) of a study row (T_s: the row's, else the grid's model config)."""
    spec = _spec(results, model)
    t = (spec.get("model") or {}).get("t_steps", results.grid["model_config"]["t_steps"])
    return int(t), float(spec["train"]["spike_penalty"])


def learn_of(results: Results, model: str) -> str:
    """What a study row's LIFs learn (`ModelConfig.lif_learn`: the row's, else the grid's; "none": fixed)."""
    return str((_spec(results, model).get("model") or {}).get(
        "lif_learn", results.grid["model_config"].get("lif_learn", "none")))


def study_rows(results: Results) -> list[str]:
    """The study's rows with finished runs that have energy reports, by T_s then penalty."""
    rows = [m for m in results.grid["models"] if _is_study_row(_spec(results, m))
            and any(r.energy for r in results.runs.get(m, []))]
    return sorted(rows, key=lambda m: (*point_of(results, m), learn_of(results, m) != "none", learn_of(results, m)))


def _candidates(results: Results, model: str) -> list[str]:
    info = twin_info(results, model)
    own = [info["twin"]] if info and any(r.energy for r in results.runs.get(info["twin"], [])) else []
    qnn = qnn_twin_of(results, model)
    return own + ([qnn] if qnn and any(r.energy for r in results.runs[qnn]) else [])


def _success(results: Results, model: str) -> float:
    return mean_std([r.closed_loop["success_rate"] for r in results.runs[model]])[0]


def candidate_twins(results: Results, model: str, memory: str) -> dict[str, dict[str, float]]:
    """Each candidate twin of a point (its own float twin, its equal-bit QNN twin) -> per profile its
    joules per decision as an ANN at its best under `memory`, mean over its seeds."""
    pricing = Pricing(DATAFLOW, memory, ANN)
    return {t: twin_priced(results, t, pricing) for t in _candidates(results, model)}


def fair_twins(results: Results, model: str, memory: str) -> dict[str, tuple[str, float]]:
    """Per profile (strongest fair twin, its joules per decision) under `memory`: the cheaper candidate."""
    priced = candidate_twins(results, model, memory)
    out = {}
    for p in dict.fromkeys(p for js in priced.values() for p in js):
        js = [(t, js[p]) for t, js in priced.items() if js.get(p)]
        if js:
            out[p] = min(js, key=lambda x: x[1])
    return out


def meets(ratio: float, success_gap_points: float, target: dict = TARGET) -> bool:
    """One profile's half of the target: at most over_twin x the twin's joules and closed-loop success
    at most success_points below the twin's (the gap: the policy's success minus the twin's, in points)."""
    return ratio <= target["over_twin"] and success_gap_points >= -target["success_points"]


def _gap(success: float, twin_success: float) -> float:
    """Success minus the twin's, in points (rounded at 1e-9: 100 episodes give exact hundredths)."""
    return round(100 * (success - twin_success), 9)


def _mean_or_none(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return mean_std(vals)[0] if vals else None


def _breakeven(reps: list[dict], twin: tuple[str, float], profile: str, memory: str, factor: float,
               t_steps: int) -> dict[str, Any]:
    """energy.breakeven against factor x the twin's joules, per seed, mean over the seeds that have one."""
    per = []
    for rep in reps:
        profiles, chosen = report_profiles(rep)
        chosen = [p for p in chosen if p.name == profile]
        be = breakeven(side_from_report(rep), chosen, profiles, Pricing(DATAFLOW, memory, ANN),
                       {DATAFLOW: {profile: (twin[0], factor * twin[1])}}, t_steps)
        per.append(be[profile][DATAFLOW])
    rates = [e["breakeven_firing_rate"] for e in per]
    ts = [e["breakeven_t_steps"] for e in per]
    return {"firing_rate": _mean_or_none(rates), "seeds_with_firing_rate": sum(v is not None for v in rates),
            "t_steps": _mean_or_none(ts), "seeds_with_t_steps": sum(v is not None for v in ts),
            "spike_free_over_target": mean_std([e["spike_free_joules_per_decision"] / (factor * twin[1])
                                                for e in per])[0]}


def points(results: Results) -> list[dict[str, Any]]:
    """One entry per study row: its point (T_s, penalty), seeds, measured firing rate (the energy
    reports' totals), per-step accuracy, closed-loop success, joules per decision on every profile
    (per-token, `HEADLINE_MEMORY`) and, per memory organisation and target profile, its strongest fair
    twin, the ratio, the success gap, whether the target is met there, and the break-even (against
    the twin at 1x and at the target's 0.5x)."""
    out = []
    for model in study_rows(results):
        runs = [r for r in results.runs[model] if r.energy]
        reps = [r.energy for r in runs]
        t, lam = point_of(results, model)
        success = mean_std([r.closed_loop["success_rate"] for r in runs])[0]
        head = [repriced(rep, Pricing(DATAFLOW, HEADLINE_MEMORY, ANN))["energy"] for rep in reps]
        entry = {"model": model, "t_steps": t, "spike_penalty": lam, "lif_learn": learn_of(results, model),
                 "seeds": len(runs),
                 "firing_rate": mean_std([rep["totals"]["firing_rate"] for rep in reps])[0],
                 "train_spike_rate": _mean_or_none([r.history[-1].get("train_spike_rate") if r.history else None
                                                    for r in runs]),
                 "accuracy": mean_std([r.test["accuracy"] for r in runs])[0], "success": success,
                 "joules": {p: mean_std([e[p]["joules_per_decision"] for e in head])[0] for p in head[0]},
                 "memory": {}}
        for memory in MEMORIES:
            twins, every = fair_twins(results, model, memory), candidate_twins(results, model, memory)
            per_memory = {}
            for p in TARGET["profiles"]:
                if p not in twins:
                    continue
                name, tj = twins[p]
                js = [repriced(rep, Pricing(DATAFLOW, memory, ANN))["energy"][p]["joules_per_decision"] for rep in reps]
                ratio = mean_std([j / tj for j in js])[0]
                tsucc = _success(results, name)
                gap = _gap(success, tsucc)
                per_memory[p] = {"twin": name, "twin_joules": tj, "twin_success": tsucc, "joules": mean_std(js)[0],
                                 "ratio": ratio, "success_gap_points": gap, "met": meets(ratio, gap),
                                 "candidates": {c: {"joules": by[p], "ratio": mean_std([j / by[p] for j in js])[0],
                                                    "success": _success(results, c)}
                                                for c, by in every.items() if by.get(p)},
                                 "breakeven": _breakeven(reps, twins[p], p, memory, 1.0, t),
                                 "breakeven_at_target": _breakeven(reps, twins[p], p, memory, TARGET["over_twin"], t)}
            if per_memory:
                met = all(q in per_memory and per_memory[q]["met"] for q in TARGET["profiles"])
                entry["memory"][memory] = {"met": met, "profiles": per_memory}
        out.append(entry)
    return out


def _twin_rows(results: Results, pts: list[dict]) -> list[str]:
    names = []
    for p in pts:
        names += _candidates(results, p["model"])
    return list(dict.fromkeys(names))


def twin_points(results: Results, pts: list[dict], memory: str = HEADLINE_MEMORY) -> list[dict[str, Any]]:
    """The twins the study's points are priced against: joules per decision as ANNs at their best
    (per-token, `memory`), per-step accuracy and closed-loop success, mean over their seeds."""
    out = []
    for t in _twin_rows(results, pts):
        runs = results.runs[t]
        bits = (_spec(results, t).get("model") or {}).get("act_bits")
        out.append({"model": t, "act_bits": bits, "seeds": len(runs),
                    "accuracy": mean_std([r.test["accuracy"] for r in runs])[0], "success": _success(results, t),
                    "joules": twin_priced(results, t, Pricing(DATAFLOW, memory, ANN))})
    return out


def pareto_points(pts: list[dict], twins: list[dict], profile: str,
                  memory: str = HEADLINE_MEMORY) -> list[dict[str, Any]]:
    """(name, joules per decision on `profile`, closed-loop success, twin or not, on the front) of every
    point and twin; the front: nothing else is at most as dear and at least as successful, and strictly
    one of them. A point carries its measured firing rate and its break-even rate against its strongest
    fair twin (at 1x and at the target's 0.5x) under `memory`."""
    out = []
    for p in pts:
        if profile not in p["joules"]:
            continue
        fair = _at(p, memory, profile)
        out.append({"name": p["model"], "t_steps": p["t_steps"], "spike_penalty": p["spike_penalty"],
                    "lif_learn": p.get("lif_learn", "none"),
                    "joules": (fair["joules"] if fair else p["joules"][profile]), "success": p["success"],
                    "twin": False, "firing_rate": p["firing_rate"],
                    "breakeven_firing_rate": fair["breakeven"]["firing_rate"] if fair else None,
                    "breakeven_firing_rate_at_target": fair["breakeven_at_target"]["firing_rate"] if fair else None})
    for t in twins:
        if t["joules"].get(profile):
            out.append({"name": t["model"], "joules": t["joules"][profile], "success": t["success"], "twin": True})
    for p in out:
        p["front"] = not any(q is not p and q["joules"] <= p["joules"] and q["success"] >= p["success"]
                             and (q["joules"] < p["joules"] or q["success"] > p["success"]) for q in out)
    return out


_LEARN_TAG = {"leak": "PLIF", "threshold": "θ", "both": "PLIF+θ"}  # a learnable point's tag in the figures
_LEARN_WORDS = {"none": "fixed", "leak": "learnable leak", "threshold": "learnable threshold",
                "both": "learnable leak and threshold"}


def _rate(v: float | None) -> str:
    return "none" if v is None else f"{v:.3f}"


def _at(point: dict, memory: str, profile: str) -> dict | None:
    """A point's entry against its strongest fair twin on `profile` under `memory` (None if not priced)."""
    return point["memory"].get(memory, {}).get("profiles", {}).get(profile)


def _short(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def _closest(pts: list[dict], memory: str) -> dict | None:
    """The point nearest the target under `memory`: among those within the success margin on both
    profiles, else all, the one whose dearer profile's ratio is lowest."""
    have = [p for p in pts if all(_at(p, memory, q) for q in TARGET["profiles"])]
    if not have:
        return None
    ok = [p for p in have if all(_at(p, memory, q)["success_gap_points"] >= -TARGET["success_points"]
                                 for q in TARGET["profiles"])]
    return min(ok or have, key=lambda p: max(_at(p, memory, q)["ratio"] for q in TARGET["profiles"]))


def verdict(pts: list[dict]) -> dict[str, Any]:
    """The target's outcome: the points that meet it under each memory organisation; the best ratio on
    each target profile (`HEADLINE_MEMORY`); and the point nearest the target with what it misses, by
    how much, and the firing rate and T_s it would need (energy.breakeven against 0.5x the twin)."""
    met = {m: [p["model"] for p in pts if p["memory"].get(m, {}).get("met")] for m in MEMORIES}
    best = {}
    for q in TARGET["profiles"]:
        have = [p for p in pts if _at(p, HEADLINE_MEMORY, q)]
        if have:
            b = min(have, key=lambda p: _at(p, HEADLINE_MEMORY, q)["ratio"])
            e = _at(b, HEADLINE_MEMORY, q)
            best[q] = {"model": b["model"], "ratio": e["ratio"], "twin": e["twin"], "success": b["success"],
                       "twin_success": e["twin_success"], "success_gap_points": e["success_gap_points"]}
    near = _closest(pts, HEADLINE_MEMORY)
    closest = None
    if near is not None:
        closest = {"model": near["model"], "t_steps": near["t_steps"], "spike_penalty": near["spike_penalty"],
                   "lif_learn": near.get("lif_learn", "none"), "firing_rate": near["firing_rate"],
                   "success": near["success"], "profiles": {}}
        for q in TARGET["profiles"]:
            e = _at(near, HEADLINE_MEMORY, q)
            closest["profiles"][q] = {
                "twin": e["twin"], "ratio": e["ratio"], "energy_met": e["ratio"] <= TARGET["over_twin"],
                "over_target": e["ratio"] / TARGET["over_twin"], "success_gap_points": e["success_gap_points"],
                "success_met": e["success_gap_points"] >= -TARGET["success_points"],
                "needed_firing_rate": e["breakeven_at_target"]["firing_rate"],
                "needed_t_steps": e["breakeven_at_target"]["t_steps"],
                "spike_free_over_target": e["breakeven_at_target"]["spike_free_over_target"]}
    return {"met_by_memory": met, "met_anywhere": any(met.values()), "met_headline": bool(met[HEADLINE_MEMORY]),
            "best": best, "closest": closest}


_NUMBERS: dict[int, tuple[Results, dict]] = {}  # a render asks twice (summary and section): computed once


def study_numbers(results: Results) -> dict[str, Any]:
    """Every number of the section, as written to `study.json`."""
    hit = _NUMBERS.get(id(results))
    if hit is not None and hit[0] is results:
        return hit[1]
    numbers = _study_numbers(results)
    _NUMBERS.clear()
    _NUMBERS[id(results)] = (results, numbers)
    return numbers


def _study_numbers(results: Results) -> dict[str, Any]:
    pts = points(results)
    twins = twin_points(results, pts)
    return {"study": "activity regularisation (issue 27)", "target": {**TARGET, "profiles": list(TARGET["profiles"])},
            "pricing": {"dataflow": DATAFLOW, "ann": ANN, "headline_memory": HEADLINE_MEMORY,
                        "memories": list(MEMORIES)},
            "points": pts, "twins": twins,
            "pareto": {q: pareto_points(pts, twins, q) for q in TARGET["profiles"]}, "verdict": verdict(pts)}


def _cell(point: dict, profile: str) -> str:
    return " / ".join(f"{e['ratio']:.2f}" if (e := _at(point, m, profile)) else "-" for m in MEMORIES)


def points_table(numbers: dict[str, Any]) -> pd.DataFrame:
    """One row per point: T_s, penalty, seeds, firing rate, accuracy, success, J per decision on every
    profile, and on each target profile the strongest fair twin with its success, the ratio under every
    memory organisation, the success gap and the break-even rates (at 1x and 0.5x the twin)."""
    rows = []
    for p in numbers["points"]:
        row = {"model": p["model"], "T_s": p["t_steps"], "penalty": f"{p['spike_penalty']:g}",
               "LIF learns": p.get("lif_learn", "none"), "seeds": p["seeds"],
               "firing rate": f"{p['firing_rate']:.4f}", "test acc": f"{100 * p['accuracy']:.2f}%",
               "success": f"{100 * p['success']:.1f}%"}
        row |= {f"J {q}": f"{j:.3e}" for q, j in p["joules"].items()}
        for q in TARGET["profiles"]:
            e = _at(p, HEADLINE_MEMORY, q)
            row[f"{q}: fair twin (success)"] = f"{e['twin']} ({100 * e['twin_success']:.1f}%)" if e else "-"
            row[f"{q}: / twin ({', '.join(MEMORIES)})"] = _cell(p, q)
            row[f"{q}: success gap"] = f"{e['success_gap_points']:+.1f}" if e else "-"
            row[f"{q}: break-even rate 1x / 0.5x"] = (f"{_rate(e['breakeven']['firing_rate'])} / "
                                                      f"{_rate(e['breakeven_at_target']['firing_rate'])}" if e else "-")
        row["target met under"] = ", ".join(m for m in MEMORIES if p["memory"].get(m, {}).get("met")) or "none"
        rows.append(row)
    return pd.DataFrame(rows)


def twins_table(numbers: dict[str, Any]) -> pd.DataFrame:
    return pd.DataFrame([{"twin": t["model"], "activations": f"{t['act_bits']} bits" if t["act_bits"] else "float",
                          "seeds": t["seeds"], "test acc": f"{100 * t['accuracy']:.2f}%",
                          "success": f"{100 * t['success']:.1f}%",
                          **{f"J {q}": f"{j:.3e}" for q, j in t["joules"].items()}} for t in numbers["twins"]])


def plot_pareto(pareto: list[dict], profile: str, ax: Axes, host: str | None = None) -> Axes:
    """Closed-loop success against joules per decision (linear) on one profile: the study's points
    (circles, T_s by colour; diamonds where the LIFs learn leak or threshold) and the twins (squares);
    filled on the Pareto front; each point labelled with its penalty, measured firing rate and
    break-even rates against its strongest fair twin, the labels clear of each other (`label_points`).
    `host`: the profile pricing a neuromorphic profile's host work (default: the shipped profile's)."""
    colours = {1: "tab:blue", 2: "tab:orange", 4: "tab:green"}
    pareto = [{**p, "joules": 1e6 * p["joules"]} for p in pareto]  # microjoules: no offset text on the axis
    texts, tints = [], []
    for p in pareto:
        if p["twin"]:
            ax.scatter(p["joules"], p["success"], marker="s", s=55, edgecolors="k",
                       facecolors="tab:red" if p["front"] else "none", zorder=3)
            texts.append(p["name"])
            tints.append("black")
            continue
        c = colours.get(p["t_steps"], "tab:gray")
        learn = p.get("lif_learn", "none")
        ax.scatter(p["joules"], p["success"], marker="o" if learn == "none" else "D", s=40, edgecolors=c,
                   facecolors=c if p["front"] else "none", zorder=3)
        tints.append(c)
        texts.append(f"T{p['t_steps']} λ{p['spike_penalty']:g}{'' if learn == 'none' else ' ' + _LEARN_TAG[learn]} "
                     f"r {p['firing_rate']:.2f} "
                     f"r* {_short(p['breakeven_firing_rate'])}/{_short(p['breakeven_firing_rate_at_target'])}")
    front = sorted((p for p in pareto if p["front"]), key=lambda p: p["joules"])
    if len(front) > 1:
        ax.step([p["joules"] for p in front], [p["success"] for p in front], where="post", color="k", alpha=0.3)
    for t, c in colours.items():
        ax.scatter([], [], marker="o", edgecolors=c, facecolors="none", label=f"spike-driven, T_s {t}")
    if any(p.get("lif_learn", "none") != "none" for p in pareto):
        ax.scatter([], [], marker="D", edgecolors="k", facecolors="none", label="learnable leak/threshold")
    ax.scatter([], [], marker="s", edgecolors="k", facecolors="none", label="twin (ANN at its best)")
    ax.scatter([], [], marker="o", edgecolors="k", facecolors="k", label="on the Pareto front (filled)")
    xs, ys = [p["joules"] for p in pareto], [p["success"] for p in pareto]
    ax.set_xlim(0, 1.1 * max(xs, default=1))
    ax.set_xlabel(f"µJ per decision ({profile}, {DATAFLOW}, {HEADLINE_MEMORY} memory)")
    ax.set_ylabel("closed-loop success")
    if host is None:
        from strl.energy.costs import builtin_profiles

        prof = builtin_profiles().get(profile)
        host = prof.host if prof is not None and not prof.mac_on_chip else None
    note = f"\non {profile} the twins run on the host, priced at {host}" if host else ""
    ax.set_title(f"activity regularisation ({profile}); label: T_s, λ, r = firing rate, r* = break-even rate at "
                 f"1x / 0.5x the fair twin{note}", fontsize=8)
    ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    label_points(ax, xs, ys, texts, tints, fontsize=5.5)
    return ax


def _met_words(v: dict[str, Any]) -> str:
    t = TARGET
    goal = (f"a spiking policy at <= {t['over_twin']}x its strongest fair twin on cmos45-int8 and on Loihi (same "
            f"memory terms), with closed-loop success within {t['success_points']:g} points of that twin's")
    if v["met_anywhere"]:
        where = "; ".join(f"{m}: {', '.join(ms)}" for m, ms in v["met_by_memory"].items() if ms)
        return f"Target ({goal}): met ({where})."
    c = v["closest"]
    if c is None:
        return f"Target ({goal}): not assessed (no point with both twins priced)."
    parts = []
    for q, e in c["profiles"].items():
        text = (f"on {q} it costs {e['ratio']:.2f}x {e['twin']} (" + ("energy met" if e["energy_met"] else
                f"missed: {e['over_target']:.2f}x the {t['over_twin']}x target") +
                f"), success {e['success_gap_points']:+.1f} points from the twin's ("
                + ("met" if e["success_met"] else
                   f"missed by {-e['success_gap_points'] - t['success_points']:.1f} points") + ")")
        if not e["energy_met"]:
            if e["needed_firing_rate"] is not None:
                text += (f"; at 0.5x it would need to fire at {e['needed_firing_rate']:.3f} "
                         f"(it fires at {c['firing_rate']:.3f})")
            else:
                text += (f"; no firing rate reaches 0.5x: its spike-free work alone costs "
                         f"{e['spike_free_over_target']:.2f}x the target")
            if e["needed_t_steps"] is not None:
                text += (f", or T_s {e['needed_t_steps']:.2f} at its rate (it runs {c['t_steps']}"
                         + ("; below 1: out of reach by T_s alone" if e["needed_t_steps"] < 1 else "") + ")")
            else:
                text += ", and no T_s reaches it at its rate"
        parts.append(text)
    learn = c.get("lif_learn", "none")
    return (f"Target ({goal}): missed by every point under every memory organisation. Nearest under "
            f"{HEADLINE_MEMORY} memory: {c['model']} (T_s {c['t_steps']}, penalty {c['spike_penalty']:g}, "
            + ("" if learn == "none" else f"{_LEARN_WORDS[learn]}, ") +
            f"{100 * c['success']:.1f}% success): " + "; ".join(parts) + ".")


def weaker_twin_lines(pts: list[dict], memory: str = HEADLINE_MEMORY) -> list[str]:
    """Where a point's strongest fair twin (the cheaper) succeeds more than the target's margin less
    often than its other candidate, the point's ratio to that better twin too, per T_s and profile."""
    seen: dict[tuple, list[str]] = {}
    for p in pts:
        for q in TARGET["profiles"]:
            e = _at(p, memory, q)
            if not e:
                continue
            better = [(c, v) for c, v in e["candidates"].items()
                      if c != e["twin"] and _gap(v["success"], e["twin_success"]) > TARGET["success_points"]]
            for c, v in better:
                key = (p["t_steps"], e["twin"], c)
                seen.setdefault(key, []).append(
                    f"{p['model']} {q} {v['ratio']:.2f}x (success {_gap(p['success'], v['success']):+.1f} points)")
    return [f"- At T_s {t} the cheaper twin {tw} closes the loop in {pct_} of episodes, more than "
            f"{TARGET['success_points']:g} points below {c}'s {pct_c}: against {c} instead ({memory} memory): "
            + "; ".join(items) + "."
            for (t, tw, c), items in seen.items()
            for pct_, pct_c in [(_pct_of(pts, memory, t, tw), _pct_of(pts, memory, t, c))]]


def _pct_of(pts: list[dict], memory: str, t: int, twin: str) -> str:
    for p in pts:
        for q in TARGET["profiles"]:
            e = _at(p, memory, q)
            if p["t_steps"] == t and e and twin in e["candidates"]:
                return f"{100 * e['candidates'][twin]['success']:.1f}%"
    return "n/a"


def summary_lines(numbers: dict[str, Any]) -> list[str]:
    """The study's sentences, from its numbers."""
    pts, v = numbers["points"], numbers["verdict"]
    if not pts:
        return []
    lines = []
    for t, learn in sorted({(p["t_steps"], p.get("lif_learn", "none")) for p in pts},
                           key=lambda k: (k[0], k[1] != "none", k[1])):
        mine = [p for p in pts if p["t_steps"] == t and p.get("lif_learn", "none") == learn]
        lines.append(f"- Activity penalty at T_s {t}" + ("" if learn == "none" else f" ({_LEARN_WORDS[learn]})")
                     + ": " + "; ".join(
            f"penalty {p['spike_penalty']:g}: fires at {p['firing_rate']:.3f}, {100 * p['accuracy']:.2f}% per step, "
            f"{100 * p['success']:.1f}% success, {p['joules'].get('cmos45-int8', float('nan')):.2e} J on cmos45-int8"
            for p in mine) + ".")
    best = "; ".join(f"on {q} {b['ratio']:.2f}x ({b['model']} against {b['twin']}, {100 * b['success']:.1f}% success "
                     f"against the twin's {100 * b['twin_success']:.1f}%)" for q, b in v["best"].items())
    if best:
        lines.append(f"- Best ratio to the strongest fair twin ({DATAFLOW}, {HEADLINE_MEMORY} memory): {best}.")
    lines.append("- " + _met_words(v))
    return lines + learn_lines(pts) + weaker_twin_lines(pts)


def headline(numbers: dict[str, Any]) -> str:
    """One sentence on the study's nearest point to the target (its ratio to the strongest fair twin on
    each target profile, its success against the twin's) and whether the target is met; the README
    holds it (benchmarks/sparsity_table.py)."""
    v = numbers["verdict"]
    c = v.get("closest")
    if v["met_anywhere"]:
        return "A spiking policy meets the target of <= 0.5x its strongest fair twin at that twin's success."
    if c is None:
        return "No point of the study has both twins priced yet."
    learn = c.get("lif_learn", "none")
    what = (f"T_s {c['t_steps']}, activity penalty {c['spike_penalty']:g}"
            + ("" if learn == "none" else f", {_LEARN_WORDS[learn]}"))
    costs = " and ".join(f"{e['ratio']:.2f}x on {q}" for q, e in c["profiles"].items())
    twins = sorted({e["twin"] for e in c["profiles"].values()})
    gaps = sorted({e["success_gap_points"] for e in c["profiles"].values()})
    return (f"In the activity-regularisation study (the spike-driven STRL with walls observed, tiny preset, "
            f"{HEADLINE_MEMORY} memory) the spiking policy nearest the target ({what}; "
            f"{100 * c['success']:.1f}% closed-loop success, "
            f"{gaps[0]:+.1f} points from its twin's) costs {costs} against its strongest fair twin "
            f"({', '.join(twins)}): the target of <= {TARGET['over_twin']}x is missed.")


def learn_lines(pts: list[dict], memory: str = HEADLINE_MEMORY) -> list[str]:
    """Each point whose LIFs learn leak or threshold beside the fixed-neuron point at the same (T_s,
    penalty): firing rate, closed-loop success and the ratio to the strongest fair twin on each target
    profile, the fixed one's first."""
    fixed = {(p["t_steps"], p["spike_penalty"]): p for p in pts if p.get("lif_learn", "none") == "none"}
    out = []
    for p in pts:
        ref = fixed.get((p["t_steps"], p["spike_penalty"]))
        if p.get("lif_learn", "none") == "none" or ref is None:
            continue
        ratios = "; ".join(f"{q} {_short((_at(ref, memory, q) or {}).get('ratio'))}x -> "
                           f"{_short((_at(p, memory, q) or {}).get('ratio'))}x" for q in TARGET["profiles"])
        out.append(f"- {_LEARN_WORDS[p['lif_learn']].capitalize()} at T_s {p['t_steps']}, penalty "
                   f"{p['spike_penalty']:g} ({ref['model']} -> {p['model']}, {ref['seeds']} -> {p['seeds']} seeds): "
                   f"firing rate {ref['firing_rate']:.3f} -> {p['firing_rate']:.3f}, success "
                   f"{100 * ref['success']:.1f}% -> {100 * p['success']:.1f}%, fair-twin ratio ({memory}) {ratios}.")
    return out


def _applies(results: Results) -> bool:
    return bool(study_rows(results))


def _summary(results: Results) -> list[str]:
    return summary_lines(study_numbers(results))


def _parts(results: Results, figs: Path) -> list[str]:
    numbers = study_numbers(results)
    write_json(Path(results.root) / STUDY_JSON, numbers)
    parts = ["## Activity regularisation: the spike-driven STRL against its strongest fair twin (issue 27)",
             "The spike-driven STRL with walls observed at T_s 1, 2 and 4, trained with `--spike-penalty` lambda "
             "(strl/activity.py: lambda x the LIFs' firing rate added to the loss; 0 is the unpenalised reference, "
             "trained in this folder); the rows ending in `-learn` also learn each LIF layer's leak and threshold "
             "(`--lif-learn both`, strl/lif.py). Each point against its strongest fair twin: per profile and memory "
             f"organisation the cheaper of `ann-sd-walls` and the equal-bit QNN twin at its T_s "
             "(ceil(log2(T_s + 1))-bit activations, 8-bit weights), both priced as ANNs at their best (zero-skip; a "
             "QNN at its own widths); both sides' committed counts priced again in memory under the same terms "
             f"({DATAFLOW}; ratios under {', '.join(MEMORIES)}). The firing rate is the energy report's (held-out "
             "trajectories); break-even rates are energy/breakeven.py's linear spike model against the twin at 1x "
             "and at the target's 0.5x. Numbers: `study.json` beside this report.",
             "\n".join(summary_lines(numbers)), md(points_table(numbers)),
             "The twins (ANNs at their best, " f"{DATAFLOW}, {HEADLINE_MEMORY} memory):", md(twins_table(numbers))]
    for q in TARGET["profiles"]:
        draw = lambda ax, q=q: plot_pareto(numbers["pareto"][q], q, ax)  # noqa: E731
        name = figure(figs / f"sparsity-pareto-{q}.png", draw, (8, 5.5))
        parts.append(f"![activity regularisation pareto {q}](figures/{name})")
    return parts


# the study's section of the report, after the grid's tables
SECTION = Section("activity regularisation", applies=_applies, parts=_parts, summary=_summary)
