"""``twip tune save``: the values in force written back into the robot file, round trip.

The file is read and written with tomlkit (a style-preserving TOML library), never by string
edits: comments, blank lines, key order and the untouched values stay as they were, byte for byte.
A parameter is written only when its value in force differs from what the file gives today (the
file as the firmware reads it, :func:`firmware_py.config.firmware_config`: a key left out gives its
default, the torque limit the drives' limit), compared as float32 (the bus's precision), so a file
saved right after a restart is unchanged. A value is written as the shortest decimal that reads
back as the same float32 (``2.6``, not 2.5999999046325684); a key that is absent is added at the
end of its table (the table is added when absent too).

Parameters of the change class ``restart`` are read at start-up and cannot be changed over the
bus: their values in force are the file's as the firmware started, and are not written (an edit of
the file since then is kept). With ``[controller] design = "lqr"``, the four gains the design gives
are tuned values once changed: they are written, and the design's keys become comments (the file
cannot give both, firmware_py.config).

The result is checked as ``twip check`` reads it (:func:`tools.robotfile.check`) before it
replaces anything; the file it replaces is kept as ``FILE.bak``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hal.param_table import ParamInfo

from .client import f32, f32_text

__all__ = ["SaveResult", "plan_changes", "write_saved"]


@dataclass
class SaveResult:
    """What ``save`` did: ``changed`` (key path, old, new: the file's value before, None when absent),
    ``path`` written, ``backup`` (None: nothing replaced), ``commented`` (design keys made comments)."""

    path: Path
    changed: list[tuple[str, Any, Any]] = field(default_factory=list)
    backup: Path | None = None
    commented: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "path": str(self.path),
            "backup": None if self.backup is None else str(self.backup),
            "changed": [{"key": k, "was": a, "now": b} for k, a, b in self.changed],
            "commented": self.commented,
        }


def _from_file(fw: Any, p: ParamInfo) -> Any:
    """``p``'s value as the file gives it today (its default where the file leaves it out)."""
    table = p.key.split(".", 1)[0]
    obj = fw.controller if table == "controller" else fw.safety
    return getattr(obj, p.name)


def _toml_value(p: ParamInfo, v: float) -> Any:
    return int(round(v)) if p.integer else float(f32_text(v))


def plan_changes(config: str | Path, values: list[tuple[ParamInfo, float]]) -> list[tuple[ParamInfo, float]]:
    """The parameters whose value in force (``values``) differs, as float32, from ``config``'s."""
    from firmware_py.config import firmware_config

    fw = firmware_config(config)
    out = []
    for p, v in values:
        if p.change == "restart":
            continue
        if f32(float(_from_file(fw, p))) != f32(v):
            out.append((p, v))
    return out


def write_saved(config: str | Path, values: list[tuple[ParamInfo, float]], out: str | Path | None = None) -> SaveResult:
    """Write ``values`` (parameter, value in force) into the robot file ``config`` (or into ``out``,
    a new file from ``config``'s text); :class:`ValueError` (one line) when the result would not
    pass ``twip check``: nothing is then written."""
    import tomlkit

    from firmware_py.config import DESIGN_KEYS, DESIGNED

    from ..robotfile import check

    src = Path(config)
    dst = Path(out) if out is not None else src
    text = src.read_text(encoding="utf-8")
    doc = tomlkit.parse(text)
    res = SaveResult(dst)
    changes = plan_changes(src, values)
    for p, v in changes:
        table, key = p.key.split(".", 1)
        if table not in doc:
            doc[table] = tomlkit.table()
        tbl = doc[table]
        was = tbl.get(key)
        new = _toml_value(p, v)
        tbl[key] = new
        res.changed.append((p.key, None if was is None else _plain(was), new))
    ctl = doc.get("controller")
    if ctl is not None and "design" in ctl and any(p.name in DESIGNED for p, _ in changes):
        for p, v in values:  # the design gave these four: all of them are written, then the design goes
            if p.name in DESIGNED and p.name not in ctl:
                ctl[p.name] = _toml_value(p, v)
                res.changed.append((p.key, None, ctl[p.name]))
        for k in DESIGN_KEYS:
            if k in ctl:
                line = f"{k} = {tomlkit.dumps({k: ctl[k]}).strip().split('=', 1)[1].strip()}"
                ctl.remove(k)
                ctl.add(tomlkit.comment(f"{line}  (twip tune save: replaced by the gains in force)"))
                res.commented.append(k)
    if not res.changed:
        if dst != src:
            _write(dst, text, res)
        return res
    new_text = tomlkit.dumps(doc)
    # checked as twip check reads it before anything is replaced
    fd, tmp = tempfile.mkstemp(prefix=".twip-tune-", suffix=".toml", dir=str(dst.parent))
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(new_text)
        try:
            check(tmp)
        except ValueError as exc:
            raise ValueError(f"{dst}: the saved file would not pass twip check: {_strip(str(exc), tmp)}") from None
    finally:
        os.unlink(tmp)
    _write(dst, new_text, res)
    return res


def _write(dst: Path, text: str, res: SaveResult) -> None:
    """``text`` into ``dst`` atomically; an existing ``dst`` is kept as ``dst.bak`` first."""
    if dst.exists():
        bak = dst.with_name(dst.name + ".bak")
        shutil.copy2(dst, bak)
        res.backup = bak
    fd, tmp = tempfile.mkstemp(prefix=".twip-tune-", suffix=".toml", dir=str(dst.parent))
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    if dst.exists():
        shutil.copymode(dst, tmp)
    os.replace(tmp, dst)


def _plain(item: Any) -> Any:
    """A tomlkit item as a plain Python value."""
    unwrap = getattr(item, "unwrap", None)
    return unwrap() if unwrap is not None else item


def _strip(msg: str, tmp: str) -> str:
    return msg.replace(f"{tmp}: ", "")
