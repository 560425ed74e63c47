"""A JSON file the commands read back is untrusted input (issue 29): `load_json` bounds it on the raw
bytes, parses it, and checks it against a JSON Schema, refusing a bad one in one line naming the
file and the field (`grid.json: models.dt.kind: missing`), never a traceback. Here, below every
room, so that each room keeps its own files' schemas (strl.energy.schema: energy.json;
strl.reports.schema: a results folder's other files) and all read them one way.

Library: jsonschema (Draft 2020-12). The schemas are data in the standard that describes JSON
files (anyone can check a folder with them, in any language), the readers keep the plain dicts
they index, and each error carries the path to its field (`absolute_path`), which is all the one
line needs; pydantic would have turned every reader into attribute access on models for the same
checks. Each schema states what the readers use (a file may hold more; only those fields are
typed), with bounds wherever a value becomes a file name, an index or a loop.

Before parsing, a file is refused when it is larger than `MAX_BYTES` or nested deeper than
`MAX_DEPTH`, or when it holds a string longer than `MAX_STRING` bytes, a NUL character or half a
surrogate pair, wherever it sits (all counted on the raw bytes, so a deep array is never built).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
from jsonschema import Draft202012Validator
from jsonschema.exceptions import ValidationError, best_match

from strl.errors import DataError

__all__ = ["MAX_BYTES", "MAX_DEPTH", "MAX_STRING", "NAME", "TEXT", "NUM", "NUM_OR_NULL", "FRACTION",
           "FRACTION_OR_NULL", "NONNEG", "NONNEG_OR_NULL", "INT", "POS", "INT_OR_NULL", "obj", "named",
           "load_json", "scan", "nesting_depth", "check"]

MAX_BYTES = 16 * 2**20  # the largest committed file is 152 KB (a study.json); an energy.json is about 90 KB
MAX_DEPTH = 24  # an energy.json nests 7 deep (ann_baseline.dense_same_network.energy.<p>.breakdown.<op>.count)
MAX_STRING = 20_000  # bytes of any one string in the file (a report's notes are sentences)

# a name that becomes a file or folder name (a grid row: <row>/seed<k>/, figures/curves-<row>-loss.png;
# an energy profile: figures/energy-<profile>.png): no separator, no dot-only name, short
# (`(?![\s\S])` ends the string: Python's `$` would let a trailing newline through)
NAME = {"type": "string", "pattern": r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,63}(?![\s\S])",
        "description": "a name of letters, digits and . _ + - (at most 64, no path separator)"}
TEXT = {"type": "string", "maxLength": 500, "pattern": r"^[^\x00-\x1f\x7f]*(?![\s\S])",
        "description": "one line of text (at most 500 characters, no control characters)"}
NUM = {"type": "number"}
NUM_OR_NULL = {"type": ["number", "null"]}
FRACTION = {"type": "number", "minimum": 0, "maximum": 1, "description": "a fraction from 0 to 1"}
FRACTION_OR_NULL = {**FRACTION, "type": ["number", "null"]}
NONNEG = {"type": "number", "minimum": 0, "description": "a number of at least 0"}
NONNEG_OR_NULL = {**NONNEG, "type": ["number", "null"]}
INT = {"type": "integer", "minimum": 0, "maximum": 2**53, "description": "a whole number from 0 to 2^53"}
POS = {"type": "integer", "minimum": 1, "maximum": 1_000_000, "description": "a whole number from 1 to 1,000,000"}
INT_OR_NULL = {"type": ["integer", "null"], "minimum": 0, "maximum": 2**53}


def obj(required: tuple[str, ...] = (), **props: dict) -> dict:
    """An object that holds `required` and types `props` (other keys allowed: the writers add fields)."""
    return {"type": "object", "required": list(required), "properties": props}


def named(value: dict, max_items: int = 10_000) -> dict:
    """An object keyed by `NAME`s (grid rows, profiles)."""
    return {"type": "object", "propertyNames": NAME, "additionalProperties": value, "maxProperties": max_items}



_VALIDATORS: dict[int, Draft202012Validator] = {}


def scan(data: bytes) -> tuple[int, int]:
    """(deepest nesting of `[` and `{` outside strings, longest string in bytes) of raw JSON, counted
    on the bytes (numpy) so that nothing is parsed to count them: a quote preceded by an odd run of
    backslashes is escaped; the others open and close strings."""
    b = np.frombuffer(data, np.uint8)
    quotes = np.flatnonzero(b == ord('"'))
    if quotes.size and b"\\" in data:
        idx = np.arange(b.size)
        last_other = np.maximum.accumulate(np.where(b == ord("\\"), -1, idx))  # last non-backslash at or before i
        before = quotes - 1
        run = np.where(before >= 0, before - last_other[np.maximum(before, 0)], 0)  # backslashes just before
        quotes = quotes[run % 2 == 0]
    opens = np.flatnonzero((b == ord("[")) | (b == ord("{")))
    closes = np.flatnonzero((b == ord("]")) | (b == ord("}")))
    pos = np.concatenate([opens, closes])
    step = np.concatenate([np.ones(opens.size, np.int64), -np.ones(closes.size, np.int64)])
    order = np.argsort(pos, kind="stable")
    outside = np.searchsorted(quotes, pos[order]) % 2 == 0  # an even number of quotes before: not in a string
    depth = int(max(0, np.cumsum(step[order][outside]).max(initial=0)))
    pairs = quotes[: quotes.size // 2 * 2].reshape(-1, 2)
    longest = int((pairs[:, 1] - pairs[:, 0] - 1).max(initial=0))
    return depth, longest


def nesting_depth(data: bytes) -> int:
    """The deepest nesting of `[` and `{` outside JSON strings in `data` (`scan`)."""
    return scan(data)[0]


# in the raw file: an escaped NUL, or half of a surrogate pair (what no UTF-8 text holds)
_UNSAFE = re.compile(rb"\\u0000|\\u[dD][89abAB][0-9a-fA-F]{2}(?!\\u[dD][c-fC-F])"
                     rb"|(?<!\\u[dD][89abAB][0-9a-fA-F]{2})\\u[dD][c-fC-F][0-9a-fA-F]{2}")


def _where(err: ValidationError) -> str:
    """The field's path: `models.dt.kind`, `test.confusion[2][1]`."""
    out = ""
    for p in err.absolute_path:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else str(p))
    return out


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


_KINDS = {dict: "an object", list: "a list", str: "a string", bool: "true/false", int: "a whole number",
          float: "a number", type(None): "null"}
_TYPES = {"object": "an object", "array": "a list", "string": "a string", "boolean": "true/false",
          "integer": "a whole number", "number": "a number", "null": "null"}


def _message(err: ValidationError) -> str:
    where = _where(err)
    if err.validator == "required":
        missing = next(k for k in err.validator_value if k not in err.instance)
        return f"{where + '.' if where else ''}{missing}: missing"
    head = f"{where}: " if where else ""
    if err.validator == "type":
        want = err.validator_value if isinstance(err.validator_value, list) else [err.validator_value]
        return (f"{head}{_KINDS.get(type(err.instance), type(err.instance).__name__)} where "
                f"{' or '.join(_TYPES.get(w, w) for w in want)} belongs")
    what = err.schema.get("description") if isinstance(err.schema, dict) else None
    if err.validator in ("minItems", "maxItems"):
        what = what or f"{err.validator[:3]} {err.validator_value} items"
        return f"{head}{len(err.instance)} items: not {what}"
    if err.validator == "maxProperties":
        return f"{head}{len(err.instance)} entries: more than {err.validator_value}"
    return f"{head}{_short(err.instance)}: not {what or f'{err.validator} {_short(err.validator_value)}'}"


def check(obj: Any, schema: dict, label: str) -> Any:
    """`obj` when it satisfies `schema`, else a `DataError` of one line: `<label>: <field>: <what>`."""
    validator = _VALIDATORS.get(id(schema))
    if validator is None:
        validator = _VALIDATORS.setdefault(id(schema), Draft202012Validator(schema))
    err = best_match(validator.iter_errors(obj))
    if err is not None:
        raise DataError(f"{label}: {_message(err)}")
    return obj


def load_json(path: Path, schema: dict) -> Any:
    """Read the JSON file at `path` and check it against `schema`: bounded in size and depth before
    parsing, one `DataError` line naming the file (and the field) for anything else."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > MAX_BYTES:
            raise DataError(f"{path}: {size} bytes, larger than a results file may be ({MAX_BYTES})")
        data = path.read_bytes()
    except OSError as exc:
        raise DataError(f"{path}: cannot be read ({exc.strerror or type(exc).__name__})") from None
    if len(data) > MAX_BYTES:
        raise DataError(f"{path}: larger than a results file may be ({MAX_BYTES} bytes)")
    depth, longest = scan(data)
    if depth > MAX_DEPTH:
        raise DataError(f"{path}: nested {depth} deep (at most {MAX_DEPTH})")
    if longest > MAX_STRING:
        raise DataError(f"{path}: a string of {longest} bytes (at most {MAX_STRING})")
    if _UNSAFE.search(data):
        raise DataError(f"{path}: a string holding a NUL character or half a surrogate pair")
    try:
        obj = json.loads(data)
    except json.JSONDecodeError as exc:
        raise DataError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    except (ValueError, RecursionError) as exc:  # bad UTF-8, an integer of thousands of digits
        raise DataError(f"{path}: not valid JSON ({type(exc).__name__})") from None
    return check(obj, schema, str(path))
