"""A SocketCAN link as the kernel and python-can report it: error frames in words
(``linux/can/error.h``), python-can's ``bus.state``, and the controller's state and error counters
from ``ip -details -statistics link show`` (iproute2), before and after a listening window.

Read by ``twip doctor`` (tools/doctor.py); nothing here sends a frame or changes the link.
"""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path
from typing import Any

__all__ = [
    "CAN_ERR_CLASSES",
    "CAN_ERR_CRTL_BITS",
    "LINK_BAD",
    "LINK_WARN",
    "error_frame_text",
    "bus_state_problems",
    "parse_ip_link",
    "ip_link",
    "link_report",
]

# linux/can/error.h: the error class in the ID of an error frame, and data[1] of a controller error
CAN_ERR_CLASSES = (
    (0x001, "TX_TIMEOUT"),
    (0x002, "LOSTARB"),
    (0x004, "CRTL"),
    (0x008, "PROT"),
    (0x010, "TRX"),
    (0x020, "ACK"),
    (0x040, "BUSOFF"),
    (0x080, "BUSERROR"),
    (0x100, "RESTARTED"),
    (0x200, "CNT"),
)
CAN_ERR_CRTL_BITS = (
    (0x01, "RX_OVERFLOW"),
    (0x02, "TX_OVERFLOW"),
    (0x04, "RX_WARNING"),
    (0x08, "TX_WARNING"),
    (0x10, "RX_PASSIVE"),
    (0x20, "TX_PASSIVE"),
    (0x40, "ACTIVE"),
)
#: the kernel's CAN controller states (iproute2 ip/iplink_can.c can_state_names) that are a problem
LINK_BAD = ("ERROR-PASSIVE", "BUS-OFF", "STOPPED")
LINK_WARN = ("ERROR-WARNING",)


def error_frame_text(arbitration_id: int, data: bytes) -> str:
    """An error frame (linux/can/error.h) in words: its classes, and the controller's state bits."""
    cls = [name for bit, name in CAN_ERR_CLASSES if arbitration_id & bit]
    out = "+".join(cls) if cls else f"0x{arbitration_id:X}"
    if arbitration_id & 0x004 and len(data) > 1 and data[1]:
        out += "(" + "+".join(name for bit, name in CAN_ERR_CRTL_BITS if data[1] & bit) + ")"
    return out


def bus_state_problems(bus: Any) -> tuple[str, list[str]]:
    """python-can's ``bus.state`` (where the interface implements it; the base class always says
    ACTIVE): ``(text, problems)``."""
    import can

    try:
        st = bus.state
    except Exception as exc:  # noqa: BLE001 - an interface that cannot tell
        return f"unknown ({type(exc).__name__})", []
    if st == can.BusState.ERROR:
        return "ERROR", ["bus in error: python-can reports bus state ERROR (bus-off)"]
    if st == can.BusState.PASSIVE:
        return "PASSIVE", ["bus in error: python-can reports bus state PASSIVE (error passive)"]
    return getattr(st, "name", str(st)), []


def parse_ip_link(text: str) -> dict | None:
    """The CAN part of ``ip -json -details -statistics link show DEV`` (or of its text form, for an
    iproute2 whose JSON lacks the CAN state): ``{"operstate", "kind", "state", "berr", "xstats",
    "rx_errors", "tx_errors", "rx_dropped"}``; None when the text says nothing usable."""
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, ValueError):
        doc = None
    if isinstance(doc, list) and doc and isinstance(doc[0], dict):
        link = doc[0]
        info = link.get("linkinfo") or {}
        data = info.get("info_data") or {}
        stats = (link.get("stats64") or link.get("stats") or {}) if isinstance(link, dict) else {}
        rx, tx = stats.get("rx") or {}, stats.get("tx") or {}
        return {
            "operstate": link.get("operstate"),
            "flags": link.get("flags") or [],
            "kind": info.get("info_kind"),
            "state": data.get("state"),
            "restart_ms": data.get("restart_ms"),
            "berr": data.get("berr_counter"),
            "xstats": info.get("info_xstats") or {},
            "rx_errors": rx.get("errors"),
            "tx_errors": tx.get("errors"),
            "rx_dropped": rx.get("dropped"),
        }
    if not text or not text.strip():
        return None
    out: dict[str, Any] = {"operstate": None, "flags": [], "kind": None, "state": None, "berr": None, "xstats": {}}
    m = re.search(r"\bstate (\S+) mode", text)
    if m:
        out["operstate"] = m.group(1)
    m = re.search(r"\n\s+can\b.*?\bstate (\S+)", text)
    if m:
        out["kind"] = "can"
        out["state"] = m.group(1)
    m = re.search(r"berr-counter tx (\d+) rx (\d+)", text)
    if m:
        out["berr"] = {"tx": int(m.group(1)), "rx": int(m.group(2))}
    m = re.search(
        r"re-started bus-errors arbit-lost error-warn error-pass bus-off\s*\n\s*" + r"(\d+)\s+" * 5 + r"(\d+)", text
    )
    if m:
        keys = ("restarts", "bus_error", "arbitration_lost", "error_warning", "error_passive", "bus_off")
        out["xstats"] = dict(zip(keys, map(int, m.groups())))
    return out


def ip_link(channel: str) -> tuple[dict | None, str]:
    """What the kernel says about a SocketCAN interface: ``(parsed, how)``."""
    for argv in (
        ["ip", "-json", "-details", "-statistics", "link", "show", channel],
        ["ip", "-details", "-statistics", "link", "show", channel],
    ):
        try:
            r = subprocess.run(argv, capture_output=True, text=True, timeout=5.0)
        except (OSError, subprocess.SubprocessError):
            continue
        if r.returncode != 0:
            continue
        parsed = parse_ip_link(r.stdout)
        if parsed is not None and (parsed.get("state") is not None or parsed.get("kind") not in (None, "can")):
            return parsed, " ".join(argv[:-1])
        if parsed is not None and argv[1] != "-json":
            return parsed, " ".join(argv[:-1])
    sysdir = Path("/sys/class/net") / channel
    if sysdir.exists():
        out: dict[str, Any] = {"operstate": None, "kind": None, "state": None, "berr": None, "xstats": {}}
        try:
            out["operstate"] = (sysdir / "operstate").read_text().strip().upper()
            for k in ("rx_errors", "tx_errors", "rx_dropped"):
                out[k] = int((sysdir / "statistics" / k).read_text())
        except (OSError, ValueError):
            pass
        return out, f"/sys/class/net/{channel}"
    return None, "no ip command and no /sys/class/net entry"


def link_report(before: dict | None, after: dict | None) -> tuple[list[str], list[str]]:
    """Problems and notes from the kernel's view of a CAN interface before and after the window."""
    problems: list[str] = []
    notes: list[str] = []
    if after is None:
        return problems, notes
    flags = after.get("flags") or []
    if (after.get("operstate") == "DOWN") or (flags and "UP" not in flags):
        problems.append("bus in error: the interface is down (ip link set up ...)")
    st = after.get("state")
    if st in LINK_BAD:
        problems.append(f"bus in error: the controller is {st}")
    elif st in LINK_WARN:
        notes.append(f"the controller is {st} (error counters above 96)")
    berr = after.get("berr")
    if berr:
        notes.append(f"error counters tx {berr.get('tx')} rx {berr.get('rx')}")
    x1 = after.get("xstats") or {}
    x0 = (before or {}).get("xstats") or {}
    for key, what in (
        ("restarts", "restarts"),
        ("bus_off", "bus-off events"),
        ("error_passive", "error-passive events"),
    ):
        if key in x1:
            d = int(x1[key]) - int(x0.get(key, x1[key]))
            if d > 0:
                problems.append(f"bus in error: {d} {what} during the window")
            elif int(x1[key]):
                notes.append(f"{x1[key]} {what} since the interface came up")
    for key in ("rx_errors", "tx_errors"):
        if after.get(key) is not None and before and before.get(key) is not None:
            d = int(after[key]) - int(before[key])
            if d > 0:
                problems.append(f"bus in error: {d} {key.replace('_', ' ')} during the window (interface statistics)")
    return problems, notes
