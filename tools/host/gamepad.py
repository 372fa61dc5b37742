"""The gamepad input of twip host: a pad read through Linux evdev (PyPI ``evdev``), mapped by a
data file (``tools/host/pads/*.toml``: Xbox-style, DualShock/DualSense, 8BitDo; or a file of
one's own, made with ``twip host --input gamepad --list``).

A mapping names two axes (``speed``, ``turn``: scaled to the ``[host]`` limits, with a dead
zone and an optional inversion) and the buttons ``deadman`` (hold to drive), ``estop``,
``enable`` and ``release`` (each confirmed with ``confirm``), ``reset`` and ``disable``. The pad is
read in a thread of its own; the node is fed at least every 20 ms while the pad is there. A pad
unplugged (a read fails: ENODEV) is an input loss: the references ramp to zero at the braking
limit and the robot keeps balancing.

Never tried with a physical pad here (this machine has none): the mappings follow the kernel's
drivers' documented codes (Documentation/input/gamepad.rst), and the tests use a virtual pad
made with uinput.
"""

from __future__ import annotations

import difflib
import select
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = ["Mapping", "MappingError", "load_mapping", "MAPPINGS", "find_pads", "GamepadInput", "list_pads"]

PADS_DIR = Path(__file__).resolve().parent / "pads"
MAPPINGS = tuple(sorted(p.stem for p in PADS_DIR.glob("*.toml")))
_TABLES = {
    "pad": ("name", "match"),
    "axes": ("speed", "turn"),
    "buttons": ("deadman", "estop", "enable", "confirm", "release", "reset", "disable"),
    "options": ("invert_speed", "invert_turn", "deadzone"),
}
#: button -> the host action it triggers on press (deadman is held, not pressed)
_ACTIONS = {"estop": "estop", "enable": "enable", "confirm": "confirm", "release": "release", "reset": "reset"}


class MappingError(ValueError):
    """A mapping file or a pad that does not fit it: one line."""


@dataclass(frozen=True)
class Mapping:
    name: str
    match: tuple[str, ...]
    axes: dict  # role -> evdev ABS_* name
    buttons: dict  # role -> evdev BTN_*/KEY_* name
    invert_speed: bool = True
    invert_turn: bool = True
    deadzone: float = 0.1  # fraction of the half range around the centre that reads as zero


def _near(key: str, known) -> str:
    n = difflib.get_close_matches(key, list(known), n=1, cutoff=0.5)
    return f" (did you mean {n[0]!r}?)" if n else f" (known: {', '.join(known)})"


def load_mapping(name_or_path: str) -> Mapping:
    """A mapping by name (one of :data:`MAPPINGS`) or path: :class:`MappingError` on anything wrong."""
    p = Path(name_or_path)
    if not p.suffix and name_or_path in MAPPINGS:
        p = PADS_DIR / f"{name_or_path}.toml"
    elif not p.exists():
        raise MappingError(f"--mapping {name_or_path}: no such mapping{_near(name_or_path, MAPPINGS)} or file")
    try:
        doc = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise MappingError(f"{p}: cannot read: {e}") from None
    for t, v in doc.items():
        if t not in _TABLES:
            raise MappingError(f"{p}: unknown table [{t}]{_near(t, _TABLES)}")
        for k in v:
            if k not in _TABLES[t]:
                raise MappingError(f"{p}: {t}.{k}: unknown key{_near(k, _TABLES[t])}")
    from evdev import ecodes

    axes = dict(doc.get("axes", {}))
    buttons = dict(doc.get("buttons", {}))
    for role in _TABLES["axes"]:
        if role not in axes:
            raise MappingError(f"{p}: axes.{role}: missing (an ABS_* name, e.g. ABS_Y)")
        if not str(axes[role]).startswith("ABS_") or axes[role] not in ecodes.ecodes:
            raise MappingError(
                f"{p}: axes.{role}: {axes[role]!r} is no evdev axis{_near(str(axes[role]), _abs_names())}"
            )
    for role in ("deadman", "estop", "enable", "confirm", "release"):
        if role not in buttons:
            raise MappingError(f"{p}: buttons.{role}: missing (a BTN_* name, e.g. BTN_TL)")
    for role, b in buttons.items():
        if b not in ecodes.ecodes or not str(b).startswith(("BTN_", "KEY_")):
            raise MappingError(f"{p}: buttons.{role}: {b!r} is no evdev button{_near(str(b), _btn_names())}")
    o = doc.get("options", {})
    dz = o.get("deadzone", 0.1)
    if isinstance(dz, bool) or not isinstance(dz, (int, float)) or not 0.0 <= dz < 1.0:
        raise MappingError(f"{p}: options.deadzone: must be 0..1 (a fraction of the half range), got {dz!r}")
    pad = doc.get("pad", {})
    return Mapping(
        name=str(pad.get("name", p.stem)),
        match=tuple(pad.get("match", ())),
        axes=axes,
        buttons=buttons,
        invert_speed=bool(o.get("invert_speed", True)),
        invert_turn=bool(o.get("invert_turn", True)),
        deadzone=float(dz),
    )


def _abs_names():
    from evdev import ecodes

    return [n for n in ecodes.ecodes if n.startswith("ABS_")]


def _btn_names():
    from evdev import ecodes

    return [n for n in ecodes.ecodes if n.startswith("BTN_")]


def find_pads() -> list:
    """The input devices with both axes and buttons (evdev.InputDevice), that this user may read."""
    import evdev
    from evdev import ecodes

    out = []
    for path in evdev.list_devices():
        try:
            d = evdev.InputDevice(path)
        except OSError:
            continue
        caps = d.capabilities()
        if ecodes.EV_ABS in caps and ecodes.EV_KEY in caps:
            out.append(d)
        else:
            d.close()
    return out


def choose(pads: list, mapping_name: str | None, device: str | None):
    """(device, Mapping): ``device`` a path or None (the first pad); the mapping by name or file, or
    the one whose ``match`` fits the pad's name (else xbox). :class:`MappingError` when no pad is
    connected or the pad lacks a mapped axis or button."""
    given = load_mapping(mapping_name) if mapping_name is not None else None  # a bad file first
    if device is not None:
        import evdev

        try:
            pad = evdev.InputDevice(device)
        except OSError as e:
            raise MappingError(f"--pad {device}: cannot open: {e.strerror or e}") from None
    elif not pads:
        raise MappingError("no gamepad connected (no input device with axes and buttons in /dev/input)")
    else:
        pad = pads[0]
    if given is None:
        name = next((m for m in MAPPINGS if any(s.lower() in pad.name.lower() for s in load_mapping(m).match)), "xbox")
        given = load_mapping(name)
    check_pad(pad, given)
    m = given
    return pad, m


def check_pad(pad, m: Mapping) -> None:
    from evdev import ecodes

    caps = pad.capabilities()
    have_abs = {a for a, _info in caps.get(ecodes.EV_ABS, [])}
    have_keys = set(caps.get(ecodes.EV_KEY, []))
    for role, name in m.axes.items():
        if ecodes.ecodes[name] not in have_abs:
            raise MappingError(
                f"pad {pad.name!r} ({pad.path}) has no axis {name} for {role} (mapping {m.name}); "
                "see its axes with: twip host --input gamepad --list"
            )
    for role, name in m.buttons.items():
        if ecodes.ecodes[name] not in have_keys:
            raise MappingError(
                f"pad {pad.name!r} ({pad.path}) has no button {name} for {role} (mapping {m.name}); "
                "see its buttons with: twip host --input gamepad --list"
            )


def list_pads(duration_s: float | None, out=None) -> int:
    """``--list``: the pads and their axes and buttons, then their events live (Ctrl-C ends)."""
    from evdev import categorize, ecodes

    out = out or sys.stdout
    pads = find_pads()
    if not pads:
        raise MappingError("no gamepad connected (no input device with axes and buttons in /dev/input)")
    for d in pads:
        caps = d.capabilities(verbose=True)
        axes = [n[0] if isinstance(n, tuple) and isinstance(n[0], str) else n for n, _i in caps.get(("EV_ABS", 3), [])]
        keys = [n if isinstance(n, str) else "/".join(n) for n, _c in caps.get(("EV_KEY", 1), [])]
        print(f"{d.path}: {d.name!r} (vendor {d.info.vendor:04x}, product {d.info.product:04x})", file=out)
        print(f"  axes: {', '.join(map(str, axes))}", file=out)
        print(f"  buttons: {', '.join(keys)}", file=out)
    print("live events (move the sticks, press the buttons; Ctrl-C ends):", file=out, flush=True)
    end = None if duration_s is None else time.monotonic() + duration_s
    fds = {d.fd: d for d in pads}
    while end is None or time.monotonic() < end:
        r, _, _ = select.select(list(fds), [], [], 0.1)
        for fd in r:
            d = fds[fd]
            for ev in d.read():
                if ev.type in (ecodes.EV_ABS, ecodes.EV_KEY):
                    print(f"  {d.path} {categorize(ev)} value {ev.value}", file=out, flush=True)
    return 0


class GamepadInput:
    """Reads ``pad`` in a thread (:meth:`run`), feeds ``node`` by ``mapping``."""

    def __init__(self, node, pad, mapping: Mapping, max_speed_mps: float, max_yaw_rate_rps: float) -> None:
        from evdev import ecodes

        self.node = node
        self.pad = pad
        self.m = mapping
        self.max_speed = max_speed_mps
        self.max_yaw = max_yaw_rate_rps
        self.ax_code = {ecodes.ecodes[n]: role for role, n in mapping.axes.items()}
        self.btn_code = {ecodes.ecodes[n]: role for role, n in mapping.buttons.items()}
        self.range = {}
        for code in self.ax_code:
            info = pad.absinfo(code)
            self.range[code] = (info.min, info.max)
        self.value = {role: 0.0 for role in mapping.axes}
        self.deadman = False
        self.closed = threading.Event()  # the pad is gone (unplugged): an input loss
        self.quit = threading.Event()
        self.press_times: list[tuple[float, str, float]] = []  # (time.time(), role, the event's own time)

    def norm(self, code: int, raw: int) -> float:
        lo, hi = self.range[code]
        mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        x = 0.0 if half <= 0 else (raw - mid) / half
        dz = self.m.deadzone
        if abs(x) <= dz:
            return 0.0
        x = (abs(x) - dz) / (1.0 - dz) * (1.0 if x > 0 else -1.0)
        return max(-1.0, min(1.0, x))

    def run(self) -> None:
        from evdev import ecodes

        node = self.node
        m = self.m
        while not self.quit.is_set():
            try:
                r, _, _ = select.select([self.pad.fd], [], [], 0.02)
                events = list(self.pad.read()) if r else []
            except BlockingIOError:  # readable, yet nothing to read: not a loss
                events = []
            except (OSError, ValueError):  # ENODEV: unplugged (ValueError: its fd closed)
                self.closed.set()
                return
            for ev in events:
                if ev.type == ecodes.EV_ABS and ev.code in self.ax_code:
                    self.value[self.ax_code[ev.code]] = self.norm(ev.code, ev.value)
                elif ev.type == ecodes.EV_KEY and ev.code in self.btn_code:
                    role = self.btn_code[ev.code]
                    if role == "deadman":
                        self.deadman = ev.value != 0
                    elif ev.value == 1:  # pressed (2: autorepeat, 0: released)
                        self.press_times.append((time.time(), role, ev.timestamp()))
                        node.act(_ACTIONS.get(role, role))
            sp = -self.value["speed"] if m.invert_speed else self.value["speed"]
            tu = -self.value["turn"] if m.invert_turn else self.value["turn"]
            node.feed(sp * self.max_speed, tu * self.max_yaw, self.deadman)
