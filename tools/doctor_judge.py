"""``twip doctor``'s judgement: each expected device's messages against their expected rates (on
the clock each runs on), its states and errors by the DBC's names, and the device's verdict:
missing, silent, in error, wrong rate; a profile adds its own (``hal.catalogue.DeviceSpec``
hooks)."""

from __future__ import annotations

import bisect
from dataclasses import dataclass
from typing import Any

from hal.catalogue import (
    CLOCK_DEVICE,
    CLOCK_DEVICE_HB,
    CLOCK_REPLY,
    CLOCK_SYNC,
    MIN_EXPECTED_FRAMES,
    TOLERANCE,
    DeviceSpec,
    Expect,
    MsgSpec,
    bit_names,
)
from hal.catalogue import bits_text as _bits_text

from .doctor_catalogue import Catalogue
from .doctor_listen import Listener, Obs

__all__ = ["Window", "evaluate", "fmt_hz"]

#: a message is silent when the last part of the window holds none of it: the last
#: max(SILENT_MIN_S, SILENT_PERIODS periods) of wall time (wall-clock messages), or the last
#: max(SILENT_MIN_TICKS, SILENT_PERIODS periods) Sync ticks (messages that answer Sync)
SILENT_MIN_S = 0.5
SILENT_MIN_TICKS = 50
SILENT_PERIODS = 3.0


@dataclass
class Window:
    t0: float
    t1: float
    n_sync: int
    sync_period_s: float | None
    sim_present: bool
    nominal_period_s: float | None = None  # the robot file's control period (shown without Sync)
    lost_fraction: float = 0.0  # frames this listener's socket dropped, over all frames

    @property
    def wall_s(self) -> float:
        return self.t1 - self.t0


def _count_between_syncs(o: Obs, n_sync: int) -> int:
    """Frames heard after the first Sync and before the last one (marks 1..n_sync-1)."""
    lo = bisect.bisect_left(o.marks, 1)
    hi = bisect.bisect_left(o.marks, n_sync)
    return hi - lo


def _wall_rate(o: Obs) -> float | None:
    if o.count >= 3 and o.last > o.first:
        return (o.count - 1) / (o.last - o.first)
    return None


def fmt_hz(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:.1f} Hz" if v < 1000 else f"{v:.0f} Hz"


class _Verdicts:
    def __init__(self) -> None:
        self.problems: list[str] = []
        self.notes: list[str] = []


class _Judgement:
    """One device's verdicts, as a profile gives them (hal.catalogue.Judgement)."""

    def __init__(self, dev: DeviceSpec, v: _Verdicts) -> None:
        self.dev, self.v = dev, v

    def problem(self, text: str) -> None:
        _problem(self.dev, self.v, text)

    def note(self, text: str) -> None:
        self.v.notes.append(text)


def _judge_rate(spec: MsgSpec, o: Obs | None, w: Window, dev: DeviceSpec, v: _Verdicts, row: dict) -> None:
    """One message's measured rate against its expectation (``row`` gets the figures)."""
    e = spec.expect
    count = o.count if o is not None else 0
    wall = _wall_rate(o) if o is not None else None
    row["count"] = count
    row["wall_hz"] = wall
    if w.n_sync >= 2 and o is not None and w.sync_period_s:
        per_tick = _count_between_syncs(o, w.n_sync) / (w.n_sync - 1)
        row["bus_hz"] = per_tick / w.sync_period_s
    else:
        per_tick = None
        row["bus_hz"] = None
    if e is None:
        row["clock"] = "bus" if row["bus_hz"] is not None else "wall"
        row["rate_hz"] = row["bus_hz"] if row["bus_hz"] is not None else wall
        return
    clock = e.clock
    sync_clock = clock in (CLOCK_SYNC, CLOCK_REPLY) or (clock in (CLOCK_DEVICE,) and (w.sim_present or w.n_sync >= 2))
    if clock == CLOCK_DEVICE and dev.kind == "serial-imu":
        sync_clock = w.sim_present  # the emulated sensor writes on the simulator's clock
    if sync_clock:
        if e.period_ticks is not None:
            exp_tick = 1.0 / e.period_ticks
        elif w.sync_period_s:
            exp_tick = w.sync_period_s / e.period_s
        else:
            exp_tick = None
        row["clock"] = "bus"
        per = w.sync_period_s or w.nominal_period_s
        if e.period_s is not None:
            row["expected_hz"] = 1.0 / e.period_s
        elif per:
            row["expected_hz"] = 1.0 / (e.period_ticks * per)
        row["rate_hz"] = row["bus_hz"]
        if w.n_sync < 2:
            why = "no Sync on the bus" if clock != CLOCK_DEVICE else "no Sync on the bus: the emulation's clock stands"
            row["verdict"] = f"not expected without the firmware ({why})"
            if count:
                row["clock"], row["rate_hz"] = "wall", wall
            return
        expected_frames = exp_tick * (w.n_sync - 1)
        if count == 0:
            row["verdict"] = "none"
            return
        if expected_frames < MIN_EXPECTED_FRAMES:
            row["verdict"] = "window too short to judge"
            return
        # silent: the Syncs after its last frame
        quiet = w.n_sync - (o.marks[-1] if o.marks else 0)
        if quiet >= max(SILENT_MIN_TICKS, SILENT_PERIODS / exp_tick):
            row["verdict"] = "silent"
            _problem(dev, v, f"silent: no {spec.name} in the last {quiet} Sync ticks of the window")
            return
        tol = TOLERANCE + 1.0 / expected_frames
        got = per_tick
        low = tol + 2.0 * w.lost_fraction  # frames this listener lost can only make a rate read low
        if got / exp_tick - 1.0 > tol or 1.0 - got / exp_tick > low:
            row["verdict"] = "wrong rate"
            _rate_problem(spec, dev, v, row["bus_hz"], row["expected_hz"], "bus time", e)
            return
        row["verdict"] = "ok"
        return
    # the wall clock (and an ODrive's heartbeat)
    exp_hz = 1.0 / e.period_s
    row["clock"] = "wall"
    row["expected_hz"] = exp_hz
    row["rate_hz"] = wall
    if count == 0:
        row["verdict"] = "none"
        return
    quiet_s = w.t1 - o.last
    if quiet_s >= max(SILENT_MIN_S, SILENT_PERIODS * e.period_s):
        row["verdict"] = "silent"
        _problem(dev, v, f"silent: no {spec.name} in the last {quiet_s:.1f} s of the window (heard {count} before)")
        return
    span = o.last - o.first
    if wall is None or span < 2.0 * e.period_s or count - 1 < MIN_EXPECTED_FRAMES - 1:
        row["verdict"] = "window too short to judge"
        return
    tol = TOLERANCE + 1.0 / max(1, count - 1)
    low = tol + 2.0 * w.lost_fraction
    if clock == CLOCK_DEVICE_HB and w.sim_present:
        # the emulation: sim-clock heartbeats plus a 0.1 s wall-clock keep-alive; at least the rate
        best = max(wall, row["bus_hz"] or 0.0)
        row["rate_hz"] = best
        row["clock"] = "wall/bus"
        if best < exp_hz * (1.0 - low):
            row["verdict"] = "wrong rate"
            _rate_problem(spec, dev, v, best, exp_hz, "the faster of wall and bus time", e)
            return
        row["verdict"] = "ok (at least: the emulation also sends it on other clocks)"
        return
    if wall / exp_hz - 1.0 > tol or 1.0 - wall / exp_hz > low:
        row["verdict"] = "wrong rate"
        _rate_problem(spec, dev, v, wall, exp_hz, "wall time", e)
        return
    row["verdict"] = "ok"


def _problem(dev: DeviceSpec, v: _Verdicts, text: str) -> None:
    (v.problems if dev.expected or dev.key == "FW" else v.notes).append(text)


def _rate_problem(spec, dev, v, got, want, clock, e: Expect) -> None:
    _problem(dev, v, f"wrong rate: {spec.name} {fmt_hz(got)} ({clock}), expected {fmt_hz(want)} ({e.why})")


def _state_checks(dev: DeviceSpec, cat: Catalogue, listener: Listener, w: Window, v: _Verdicts, state: dict) -> None:
    """States and errors of one device from the watched signals (values from the DBC)."""
    from hal.protocol import DriveState, Fault, FwState, ImuStatus, NmtState

    fw_running = w.n_sync >= 2
    judge = _Judgement(dev, v)
    for spec in dev.messages:
        o = listener.obs.get(spec.frame_id)
        if o is None or not o.seen:
            continue
        for sig, values in o.seen.items():
            if dev.judge_signal is not None and dev.judge_signal(
                dev, sig, values, _last_value(o, sig, values), o.count, judge, state
            ):
                continue  # the profile's own signal
            if spec.role == "heartbeat" and dev.kind == "twip":
                latest = _last_value(o, sig, values)
                name = _enum_name(NmtState, latest)
                state["heartbeat"] = name
                if name == NmtState.STOPPED.name:
                    _problem(dev, v, f"stopped: {spec.name} State {name}")
                elif name.startswith("unknown"):
                    _problem(dev, v, f"in error: {spec.name} State {name} (not in the DBC's value table)")
            elif sig.endswith("_State") and spec.name.startswith("MotorFb_"):
                state["drive"] = _enum_name(DriveState, _last_value(o, sig, values))
                n_fault = values.get(int(DriveState.FAULT), 0)
                n_wd = values.get(int(DriveState.WATCHDOG_TRIPPED), 0)
                if n_fault:
                    _problem(dev, v, f"in error: {sig} {DriveState.FAULT.name} in {n_fault} of {o.count} frames")
                if n_wd:
                    text = f"{sig} {DriveState.WATCHDOG_TRIPPED.name} in {n_wd} of {o.count} frames"
                    if fw_running:
                        _problem(dev, v, "in error: " + text + " (commands lost while the firmware runs)")
                    else:
                        v.notes.append(text + ": no firmware commands it")
            elif sig.endswith("_Faults"):
                sigobj = cat.twip_db.get_message_by_name(spec.name).get_signal_by_name(sig)
                names = bit_names(sigobj)
                wd_bits = sum(b for b, n in names.items() if "watchdog" in n)
                union = 0
                for raw in values:
                    union |= raw
                state["faults"] = _bits_text(_last_value(o, sig, values), names)
                errs = union & ~wd_bits
                if errs:
                    frames = sum(n for raw, n in values.items() if raw & errs)
                    _problem(
                        dev,
                        v,
                        f"in error: {sig} 0x{errs:02X} {_bits_text(errs, names)} in {frames} of {o.count} frames",
                    )
                if union & wd_bits:
                    text = f"{sig} {_bits_text(union & wd_bits, names)}"
                    if fw_running:
                        _problem(dev, v, "in error: " + text + " (commands lost while the firmware runs)")
                    else:
                        v.notes.append(text + ": no firmware commands it")
            elif sig == "ImuMotion_Status":
                state["imu"] = _enum_name(ImuStatus, _last_value(o, sig, values))
                nf = values.get(int(ImuStatus.FAULT), 0)
                if nf:
                    _problem(dev, v, f"in error: {sig} {ImuStatus.FAULT.name} in {nf} of {o.count} frames")
                ns = values.get(int(ImuStatus.SATURATED), 0)
                if ns:
                    v.notes.append(f"{sig} {ImuStatus.SATURATED.name} in {ns} frames")
            elif sig == "FwStatus_State":
                name = _enum_name(FwState, _last_value(o, sig, values))
                state["firmware"] = name
                if name in (FwState.FAULT.name, FwState.ESTOP.name):
                    fault = _last_value(o, "FwStatus_Fault", o.seen.get("FwStatus_Fault", {}))
                    _problem(dev, v, f"in error: FwStatus_State {name}, FwStatus_Fault {_enum_name(Fault, fault)}")


def _last_value(o: Obs, sig: str, values: dict):
    """The last raw value of a watched signal in the window."""
    return o.latest.get(sig)


def _enum_name(enum, raw) -> str:
    if raw is None:
        return "-"
    try:
        return enum(int(raw)).name
    except ValueError:
        return f"unknown {raw}"


def evaluate(cat: Catalogue, listener: Listener, w: Window) -> dict:
    """The report: devices with their messages, states and verdicts; unknown IDs; problems."""
    devices_out = []
    problems: list[str] = []
    for dev in cat.devices:
        v = _Verdicts()
        state: dict[str, Any] = {}
        rows = []
        heard = 0
        for spec in dev.messages:
            if dev.kind == "serial-imu":
                o = listener.serial if listener.serial.count else None
            else:
                o = listener.obs.get(spec.frame_id)
            if o is not None and o.count and spec.role != "command":
                heard += o.count
        for spec in dev.messages:
            o = (listener.serial if listener.serial.count else None) if dev.kind == "serial-imu" else None
            if dev.kind != "serial-imu":
                o = listener.obs.get(spec.frame_id)
            if o is None and spec.expect is None:
                continue
            row: dict[str, Any] = {"name": spec.name, "id": spec.frame_id if spec.frame_id >= 0 else None}
            if o is not None and o.remote:
                row["remote_requests"] = o.remote
            if spec.expect is not None:
                row["expected"] = spec.expect.why
            # a device not heard at all is judged once, as missing, not message by message
            _judge_rate(spec, o, w, dev, v if heard else _Verdicts(), row)
            rows.append(row)
        status = "present" if heard else "missing"
        if dev.kind == "serial-imu":
            status = _serial_verdict(dev, listener, w, v, rows)
        else:
            if dev.judge_device is not None:  # the profile's verdict on the device as a whole
                status = dev.judge_device(dev, listener.count_of, w.n_sync, heard, _Judgement(dev, v), rows) or status
            _state_checks(dev, cat, listener, w, v, state)
        if dev.expected and status == "missing" and dev.kind != "serial-imu":
            names = ", ".join(s.name for s in dev.messages if s.expect is not None and s.role != "command")
            v.problems.insert(0, f"missing: nothing heard from it (expected {names})")
        elif dev.expected and status == "present":
            # only a heartbeat while the firmware's Sync asks for feedback
            absent = [r["name"] for r in rows if r.get("verdict") == "none" and r.get("clock") == "bus"]
            if absent:
                hb = [r["name"] for r in rows if r.get("count")]
                what = "only its " + ", ".join(hb) if hb else "nothing else"
                v.problems.insert(
                    0, f"silent: {what}, no {', '.join(absent)} although the firmware's Sync is on the bus"
                )
        if not dev.expected and heard and (dev.key.startswith("DRV_") or dev.key == "IMU"):
            v.problems.append(f"not in the robot file: {dev.key} frames on the bus ({dev.what})")
        if not dev.expected and not heard:
            continue
        if v.problems:
            verdict = "problem"
        elif dev.expected and status == "present":
            verdict = "healthy"
        else:
            verdict = status
        devices_out.append(
            {
                "name": dev.key,
                "profile": dev.profile,
                "what": dev.what,
                "expected": dev.expected,
                "status": status,
                "verdict": verdict,
                "state": state,
                "messages": rows,
                "problems": v.problems,
                "notes": v.notes,
            }
        )
        problems += [f"{dev.key}: {p}" for p in v.problems]
    unknown = []
    for (aid, ext), o in sorted(listener.unknown.items()):
        hint = _unknown_hint(cat, aid, o)
        unknown.append(
            {
                "id": aid,
                "extended": ext,
                "count": o.count,
                "wall_hz": _wall_rate(o),
                "lengths": sorted(o.lengths),
                **({"hint": hint} if hint else {}),
            }
        )
    return {"devices": devices_out, "unknown": unknown, "problems": problems}


def _unknown_hint(cat: Catalogue, aid: int, o: Obs) -> str | None:
    """What an unknown ID may be: a device of the catalogue misconfigured (its profile's hint)."""
    first = (o.seen.get("byte0") or {}).keys()
    for d in cat.devices:
        hint = d.hint(d, aid, o.lengths, first) if d.hint is not None else None
        if hint:
            return hint
    return None


def _serial_verdict(dev, listener: Listener, w: Window, v: _Verdicts, rows) -> str:
    st = listener.serial_stats
    if st.get("problem"):
        v.problems.append(st["problem"])
        return "missing"
    if st.get("note"):
        v.notes.append(st["note"])
        return "unverified"
    if not st.get("bytes"):
        if w.sim_present and w.n_sync < 2:
            v.notes.append(
                "no bytes: not expected without the firmware (the emulation writes on the simulator's clock, no Sync)"
            )
            return "unverified"
        v.problems.append(f"missing: no bytes from {dev.info['port']} in {w.wall_s:.1f} s")
        return "missing"
    v.notes.append(
        f"{st['bytes']} bytes, {st.get('frames', 0)} good frames, {st.get('checksum_errors', 0)} checksum errors, "
        f"{st.get('garbage_bytes', 0)} bytes between frames"
    )
    if not st.get("samples"):
        v.problems.append(
            f"in error: {st['bytes']} bytes but no valid {dev.profile} sample (wrong baud rate or profile?)"
        )
        return "present"
    if st.get("checksum_errors"):
        v.problems.append(f"in error: {st['checksum_errors']} frames with a wrong checksum")
    return "present"
