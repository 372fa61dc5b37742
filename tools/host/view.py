"""What the operator sees in the terminal: :func:`format_view` of :meth:`HostNode.snapshot`,
redrawn by :class:`TerminalView` at ``VIEW_HZ`` (5 times a second at least)."""

from __future__ import annotations

import math
import sys
import threading

__all__ = ["format_view", "TerminalView", "VIEW_HZ"]

VIEW_HZ = 5.0


def _n(x, fmt: str) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def format_view(s: dict) -> list[str]:
    """The view's lines (plain text, no escape codes)."""
    c, h, m, lp = s["cmd"], s["host"], s["measured"], s["loop"]
    nodes = "  ".join(f"{n} {'ok' if ok else 'MISSING'}" for n, ok in s["nodes"].items())
    host = "E-STOP LATCHED" if h["estop_latched"] else ("ENABLED" if h["enabled"] else "disabled")
    if h["pending"]:
        host += f" ({h['pending']}? press y)"
    dm = "held" if h["deadman"] and not h["input_lost"] else ("INPUT LOST" if h["input_lost"] else "released")
    fw = s["state"] + ("" if s["fault"] in ("NONE", "?") else f" fault {s['fault']}")
    if not s["status_fresh"]:
        fw += " (no FwStatus)"
    return [
        f"firmware {fw:<34} host {host}",
        f"dead-man {dm:<10} DriveCmd Enable {int(c['enable'])} EStop {int(c['estop'])} "
        f"FaultReset {int(c['fault_reset'])}  sent {h['sent']}",
        f"speed  cmd {c['v_ref_mps']:+6.2f} m/s  fw ref {_n(m['vel_ref_fw_mps'], '+6.2f')}  "
        f"measured {_n(m['vel_est_mps'], '+6.2f')} m/s   turn cmd {c['yaw_rate_ref_rps']:+5.2f} rad/s",
        f"pitch {_n(m['pitch_rad'] * 57.29577951308232 if m['pitch_rad'] is not None else None, '+6.2f')} deg  "
        f"torque R {_n(m['torque_r_nm'], '+6.2f')} L {_n(m['torque_l_nm'], '+6.2f')} N m",
        f"devices {nodes}",
        f"loop Overruns {_n(lp['overruns'], 'd')}  MissedFb {_n(lp['missed_fb'], 'd')}  "
        f"E2E CrcErrors {_n(lp['crc_errors'], 'd')} SeqErrors {_n(lp['seq_errors'], 'd')} "
        f"Timeouts {_n(lp['timeouts'], 'd')}",
        "last: " + (" | ".join(h["events"]) or "-"),
    ]


class TerminalView:
    """Redraws the view in place on ``stream`` every 1/``hz`` s (a thread)."""

    def __init__(self, node, stream=None, hz: float = VIEW_HZ, footer: str = "") -> None:
        self.node = node
        self.stream = stream if stream is not None else sys.stdout
        self.period = 1.0 / hz
        self.footer = footer
        self._stop = threading.Event()
        self._lines = 0
        self.draws = 0
        self._t: threading.Thread | None = None

    def draw(self) -> None:
        import shutil
        import textwrap

        cols = max(40, shutil.get_terminal_size((100, 24)).columns - 1)
        lines = format_view(self.node.snapshot())
        if self.footer:
            lines += textwrap.wrap(self.footer, cols)
        lines = [ln[:cols] for ln in lines]  # one screen line each: the redraw moves up by their count
        out = ""
        if self._lines:
            out += f"\x1b[{self._lines}F"  # back to the view's first line
        out += "".join(f"\x1b[2K{ln}\r\n" for ln in lines)
        self._lines = len(lines)
        try:
            self.stream.write(out)
            self.stream.flush()
        except (OSError, ValueError):  # the terminal is gone
            self._stop.set()
        self.draws += 1

    def _run(self) -> None:
        while not self._stop.wait(self.period):
            self.draw()

    def start(self) -> None:
        self._t = threading.Thread(target=self._run, name="host-view", daemon=True)
        self._t.start()

    def stop(self) -> None:
        self._stop.set()
        if self._t is not None:
            self._t.join(1.0)
