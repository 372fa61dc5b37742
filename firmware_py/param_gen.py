"""Writes ``hal/param_table.py`` and the DBC's parameter value tables from :mod:`firmware_py.tuning`.

    python -m firmware_py.param_gen           # rewrite hal/param_table.py and the two VAL_ lines
    python -m firmware_py.param_gen --check   # exit 1 (and say which) if either is stale

One source: the order and the change classes are ``firmware_py.tuning.TUNABLE``'s, the units and
ranges the parameter classes' own (``firmware_py.params.CONTROLLER_RANGES`` / ``SAFETY_RANGES``),
the defaults the classes' defaults. The generated module is checked in (as ``hal/protocol_enums.py``
is) because hal never imports firmware_py: the host's tools read the table from hal.
``tests/test_param_table.py`` regenerates both and compares, and checks that the classes, the robot
file's schema and the DBC agree.
"""

from __future__ import annotations

import argparse
import re
import sys
from dataclasses import fields
from pathlib import Path

from .params import CONTROLLER_RANGES, SAFETY_RANGES, ControllerParams, SafetyParams
from .tuning import CHANGE_CLASSES, STEP_FRACTION, TUNABLE

__all__ = ["TARGET", "DBC", "rows", "render", "render_dbc", "main"]

ROOT = Path(__file__).resolve().parent.parent
#: the generated module's path
TARGET = ROOT / "hal" / "param_table.py"
#: the DBC whose ParamReq_Id / ParamAns_Id value tables are the table's names
DBC = ROOT / "dbc" / "twip.dbc"
#: (DBC frame id, signal) of the two value tables written
VAL_SIGNALS = ((800, "ParamReq_Id"), (801, "ParamAns_Id"))


def rows() -> list[tuple]:
    """(id, name, key path, unit, lo, hi, change, default, integer, step floor) per parameter."""
    ctl, safe = ControllerParams(), SafetyParams()
    types = {f.name: str(f.type) for c in (ControllerParams, SafetyParams) for f in fields(c)}
    out = []
    seen: set[str] = set()
    for i, t in enumerate(TUNABLE):
        if t.change not in CHANGE_CLASSES:
            raise ValueError(f"{t.field}: change class {t.change!r} is not one of {CHANGE_CLASSES}")
        if t.field in seen:
            raise ValueError(f"{t.field}: listed twice in firmware_py.tuning.TUNABLE")
        seen.add(t.field)
        ranges, obj = (CONTROLLER_RANGES, ctl) if t.table == "controller" else (SAFETY_RANGES, safe)
        if t.field not in ranges:
            raise ValueError(f"{t.field}: not a numeric field of the {t.table} table's parameter class")
        lo, hi, unit = ranges[t.field]
        default = getattr(obj, t.field)
        floor = t.step_floor if t.step_floor > 0.0 else STEP_FRACTION * abs(float(default))
        integer = types[t.field] == "int"
        out.append(
            (
                i,
                t.field,
                t.key_path,
                unit,
                None if lo is None else float(lo),
                None if hi is None else float(hi),
                t.change,
                float(default),
                integer,
                float(floor),
            )
        )
    if len(out) > 256:
        raise ValueError(f"{len(out)} parameters: ParamReq_Id has 8 bits")
    return out


def _crc16(text: bytes) -> int:
    crc = 0xFFFF
    for b in text:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def _canonical(r: tuple) -> str:
    i, name, _key, unit, lo, hi, change = r[:7]
    return f"{i}|{name}|{unit}|{'' if lo is None else repr(lo)}|{'' if hi is None else repr(hi)}|{change}\n"


_TEMPLATE = '''"""Live tuning's parameter table (ParamReq / ParamAns), generated: ``python -m firmware_py.param_gen``.

Do not edit: change ``firmware_py/tuning.py`` (the order, the change classes) or the parameter classes
(``firmware_py/params.py``: units, ranges, defaults) and run the generator; tests/test_param_table.py
fails until the three agree. A parameter's id is its position (``ParamReq_Id``; the DBC's value table
names it in upper case); ``key`` is its robot-file key path; ``lo``/``hi`` its inclusive range (None:
unbounded); ``change`` its class: gain and limit settable while BALANCING (each change at most
``max_step``), safety only while not BALANCING, restart never (RESTART_REQUIRED).
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["ParamInfo", "PARAMS", "STEP_FRACTION", "TABLE_CRC", "by_name", "by_id", "table_crc", "max_step"]


class ParamInfo(NamedTuple):
    id: int
    name: str  # the parameter class's field name
    key: str  # robot-file key path, "controller.kp_vel_nms_per_m"
    unit: str
    lo: float | None  # inclusive; None: unbounded
    hi: float | None
    change: str  # "gain" | "limit" | "safety" | "restart"
    default: float  # the class's default
    integer: bool  # an integer field: a set must be a whole number
    step_floor: float  # while BALANCING a change of this size is always allowed, in unit


#: while BALANCING a gain or limit changes by at most max(STEP_FRACTION * |value in force|, step_floor)
STEP_FRACTION = {step!r}

PARAMS: tuple[ParamInfo, ...] = (
{rows}
)

_BY_NAME = {{p.name: p for p in PARAMS}}


def by_name(name: str) -> ParamInfo:
    """The parameter named ``name`` (the field name, or the DBC's upper-case name); KeyError."""
    p = _BY_NAME.get(name.lower())
    if p is None:
        raise KeyError(name)
    return p


def by_id(param_id: int) -> ParamInfo:
    """The parameter with id ``param_id``; KeyError."""
    if not 0 <= param_id < len(PARAMS):
        raise KeyError(param_id)
    return PARAMS[param_id]


def table_crc(params: tuple[ParamInfo, ...] = PARAMS) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) of the table's lines
    ``id|name|unit|lo|hi|change`` (floats as repr, an unbounded end empty), the FwParams_TableCrc."""
    crc = 0xFFFF
    for p in params:
        lo = "" if p.lo is None else repr(p.lo)
        hi = "" if p.hi is None else repr(p.hi)
        for b in f"{{p.id}}|{{p.name}}|{{p.unit}}|{{lo}}|{{hi}}|{{p.change}}\\n".encode():
            crc ^= b << 8
            for _ in range(8):
                crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def max_step(p: ParamInfo, value_in_force: float) -> float:
    """The largest change of ``p`` one request may make while BALANCING, in its unit."""
    s = STEP_FRACTION * abs(value_in_force)
    return s if s > p.step_floor else p.step_floor


#: table_crc() of PARAMS
TABLE_CRC = 0x{crc:04X}
'''


def _lit(x) -> str:
    """A source literal as ruff format writes it (double quotes)."""
    if isinstance(x, str):
        if '"' in x or "\\" in x:
            raise ValueError(f"{x!r}: no quotes or backslashes in the table's texts")
        return f'"{x}"'
    return repr(x)


def render() -> str:
    """The text of hal/param_table.py."""
    rs = rows()
    lines = []
    for r in rs:
        args = [_lit(x) for x in r]
        one = f"    ParamInfo({', '.join(args)}),"
        # as ruff format writes it: one line when it fits in 120 characters, else one argument a line
        lines.append(
            one if len(one) <= 120 else "    ParamInfo(\n" + "".join(f"        {a},\n" for a in args) + "    ),"
        )
    crc = _crc16("".join(_canonical(r) for r in rs).encode())
    return _TEMPLATE.format(step=STEP_FRACTION, rows="\n".join(lines), crc=crc)


def render_dbc(text: str) -> str:
    """``text`` (the DBC) with the ParamReq_Id / ParamAns_Id value tables the table's names."""
    names = " ".join(f'{r[0]} "{r[1].upper()}"' for r in rows())
    for fid, sig in VAL_SIGNALS:
        pat = re.compile(rf"^VAL_ {fid} {sig} .*;$", re.M)
        if len(pat.findall(text)) != 1:
            raise ValueError(f"{DBC}: expected one VAL_ {fid} {sig} line")
        text = pat.sub(f"VAL_ {fid} {sig} {names} ;", text)
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m firmware_py.param_gen", description=__doc__.split("\n")[0])
    ap.add_argument(
        "--check", action="store_true", help="only compare hal/param_table.py and the DBC with what they should be"
    )
    args = ap.parse_args(argv)
    table = render()
    dbc_now = DBC.read_text()
    dbc = render_dbc(dbc_now)
    if args.check:
        stale = [str(p) for p, now, want in ((TARGET, TARGET.read_text(), table), (DBC, dbc_now, dbc)) if now != want]
        if stale:
            print(
                f"{', '.join(stale)}: not what firmware_py/tuning.py gives: run python -m firmware_py.param_gen",
                file=sys.stderr,
            )
            return 1
        print(f"{TARGET} and {DBC}: as firmware_py/tuning.py gives")
        return 0
    TARGET.write_text(table)
    if dbc != dbc_now:
        DBC.write_text(dbc)
    print(f"wrote {TARGET} and the parameter value tables of {DBC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
