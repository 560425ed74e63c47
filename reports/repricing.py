"""Pricing a results folder's energy reports again from the counts they hold (no checkpoint, no
data): `strl-reproduce reprice RESULTS` rewrites every energy.json under the folder in place, and
the studies reprice committed reports in memory (`repriced`) to sweep an assumption.

Each report keeps its own dataflow (a grid row's per-token, the energy-dataflows/<dataflow>/...
reports theirs) and is priced on the profiles it was priced on (the built-in definitions; one the
built-ins lack keeps the report's own); the memory organisation and the ANN pricing are the
command's (default: monolithic, zero-skip: the ANN at its best). Counts are exact and unchanged
(`strl.energy.report.reprice`). The folder is priced in memory first and written only when every
report priced, each file atomically (`strl.files.write_json`).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import replace
from pathlib import Path
from typing import Any

from strl.energy.costs import CostProfile, load_profiles
from strl.energy.pricing import Pricing
from strl.energy.report import reprice
from strl.errors import DataError
from strl.files import write_json
from strl.reports import schema

__all__ = ["REPRICEABLE", "report_profiles", "own_dataflow", "repriced", "reprice_results"]

REPRICEABLE = (2, 3)  # the schemas whose counts energy.report.reprice prices again

_CACHE: OrderedDict[tuple[int, Pricing], tuple[dict, dict]] = OrderedDict()
_CACHE_SIZE = 256  # a render prices about a hundred (report, pricing) pairs


def report_profiles(d: dict[str, Any]) -> tuple[dict[str, CostProfile], list[CostProfile]]:
    """(profiles by name, the report's priced profiles): the built-in definitions, or the report's
    own (`profiles`) for a name the built-ins lack."""
    profiles = dict(load_profiles())
    try:
        names = list(d["energy"])
        for name, body in (d.get("profiles") or {}).items():
            if name not in profiles:
                profiles[name] = CostProfile.from_dict(name, body, origin="report")
        return profiles, [profiles[n] for n in names]
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"not an energy report with its profiles ({type(exc).__name__}: {exc})") from None


def own_dataflow(d: dict[str, Any]) -> str:
    """The dataflow a report was priced under (`pricing`, or an older report's `dataflow.name`)."""
    df = (d.get("pricing") or {}).get("dataflow") or (d.get("dataflow") or {}).get("name")
    if not df:
        raise DataError("the report names no dataflow (pricing.dataflow or dataflow.name)")
    return df


def repriced(d: dict[str, Any], pricing: Pricing) -> dict[str, Any]:
    """The report's counts priced under `pricing` on its own profiles, as a report dict (schema 3);
    kept for the report's lifetime (a study prices the same reports several times)."""
    key = (id(d), pricing)
    hit = _CACHE.get(key)
    if hit is not None and hit[0] is d:
        _CACHE.move_to_end(key)
        return hit[1]
    profiles, chosen = report_profiles(d)
    try:
        out = reprice(d, profiles, chosen, pricing).to_dict()
    except (KeyError, TypeError, ValueError, ZeroDivisionError) as exc:  # a field the schema leaves to the counts
        what = f"{type(exc).__name__}: {str(exc)[:120]}" if not isinstance(exc, DataError) else str(exc)
        raise DataError(f"the energy report beside {str(d.get('checkpoint', '?'))[:200]}: cannot be priced again "
                        f"({what})") from None
    _CACHE[key] = (d, out)
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return out


def _read(path: Path) -> dict[str, Any]:
    """A saved report: any JSON object (an older schema is skipped by name), checked against the
    energy report's schema where its counts are to be priced again."""
    d = schema.load_json(path, {"type": "object"})
    return schema.check(d, schema.ENERGY, str(path)) if d.get("schema_version") in REPRICEABLE else d


def reprice_results(root: Path, memory: str = "monolithic",
                    ann_pricing: str = "zero-skip") -> tuple[list[Path], list[tuple[Path, str]]]:
    """Price every energy.json under `root` again in place, each under its own dataflow with
    `memory` and `ann_pricing`; return (the paths written, (path, why) of each report skipped: one
    of a schema that holds no per-token counts, which must be counted again). Nothing is written
    unless every other report prices (a one-line error names the first that does not)."""
    pricing = Pricing("per-token", memory, ann_pricing)  # checks the choices before any file is read
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: no such results folder")
    paths = sorted(root.rglob("energy.json"))
    if not paths:
        raise DataError(f"{root}: no energy.json under it")
    out, skipped = [], []
    for path in paths:
        d = _read(path)
        if d.get("schema_version") not in REPRICEABLE:
            skipped.append((path, f"schema_version {d.get('schema_version')!r} holds no per-token counts: "
                                  "count it again (strl-energy report)"))
            continue
        try:
            profiles, chosen = report_profiles(d)
            report = reprice(d, profiles, chosen, replace(pricing, dataflow=own_dataflow(d))).to_dict()
        except (DataError, ValueError) as exc:
            raise DataError(f"{path}: {exc}") from None
        out.append((path, report))
    for path, report in out:
        write_json(path, report)
    return [p for p, _ in out], skipped
