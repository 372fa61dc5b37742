"""The fault matrix of ``twip faults`` (tools/cli/faults.py): the injected faults and their
severities on the climb and the standstill, one lockstep run over the bus per case
(:func:`run_case`), the firmware's reaction read from the recorded log and its final status
(:func:`analyse`), and the reliability table (:func:`format_rows`).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, replace

from firmware_py.params import ControllerParams
from hal.imus import DEFAULT_IMU
from sim_bus.scenarios import build

# python-can, the DBC and the runs (tools.busrun) are imported where the runs and the log reading are:
# twip's parser imports this module

KEYS = (
    "fault",
    "severity",
    "scenario",
    "detected",
    "ticks_to_detect",
    "final_state",
    "fell",
    "torque_out_of_limits",
    "bad_frames_used",
    "record",
)

ONSET = {"climb": 10.0, "standstill": 15.0}  # s: on the ramp / standing still on the ramp
DURATION = {"climb": 14.0, "standstill": 19.0}
SCENARIO = {"climb": "ramp-climb", "standstill": "ramp-standstill"}


@dataclass(frozen=True)
class Case:
    fault: str  # kind, as in sim_bus.faults
    severity: str  # the label printed
    spec: str  # the --fault spec without at=


MATRIX = (
    Case("none", "-", ""),
    Case("drop", "5 % feedback", "drop:msg=feedback,rate=0.05"),
    Case("drop", "20 % feedback", "drop:msg=feedback,rate=0.2"),
    Case("drop", "bursts of 10", "drop:msg=feedback,rate=0.01,burst=10"),
    Case("delay", "IMU 1 tick", "delay:msg=ImuMotion,ticks=1,rate=0.1"),
    Case("delay", "motor fb 3 ticks", "delay:msg=motorfb,ticks=3,rate=0.1"),
    Case("duplicate", "10 %", "duplicate:msg=feedback,rate=0.1"),
    Case("duplicate", "50 %", "duplicate:msg=feedback,rate=0.5"),
    Case("replay", "5 %, 5 ticks old", "replay:msg=feedback,rate=0.05,age=5"),
    Case("replay", "20 %, 40 ticks old", "replay:msg=feedback,rate=0.2,age=40"),
    Case("corrupt", "5 %, 1 bit", "corrupt:msg=feedback,rate=0.05,bits=1"),
    Case("corrupt", "20 %, 4 bits", "corrupt:msg=feedback,rate=0.2,bits=4"),
    Case("stuck", "IMU", "stuck:msg=ImuMotion"),
    Case("stuck", "MotorFb_R", "stuck:msg=MotorFb_R"),
    Case("silence", "IMU 20 ms", "silence:node=IMU,duration=0.02"),  # within the ride-through budget
    Case("silence", "IMU 100 ms", "silence:node=IMU,duration=0.1"),
    Case("silence", "IMU 1 s", "silence:node=IMU,duration=1.0"),
    Case("silence", "DRV_R 100 ms", "silence:node=DRV_R,duration=0.1"),
    Case("silence", "HOST 2 s", "silence:node=HOST,duration=2.0"),
    Case("flood", "5 frames/tick", "flood:id=0x001,rate=5"),
    Case("flood", "40 frames/tick", "flood:id=0x001,rate=40"),
    Case("imu-bias", "0.03 rad", "imu-bias:rad=0.03"),
    Case("imu-bias", "0.1 rad", "imu-bias:rad=0.1"),
    Case("encoder-stuck", "R", "encoder-stuck:side=R"),
    Case("driver-dead", "L", "driver-dead:side=L"),
)
QUICK = tuple(
    c
    for c in MATRIX
    if c.severity
    in (
        "-",
        "5 % feedback",
        "IMU 1 tick",
        "10 %",
        "5 %, 5 ticks old",
        "5 %, 1 bit",
        "IMU",
        "IMU 100 ms",
        "5 frames/tick",
        "0.1 rad",
        "R",
        "L",
    )
)
FRAME_LEVEL = ("drop", "delay", "duplicate", "replay", "corrupt", "flood")


def parse_sim_faults(stderr: str) -> dict:
    """The simulator's injection counts from its exit line (``faults={...}`` JSON), or {}."""
    m = re.search(r"faults=(\{.*\})", stderr)
    if not m:
        return {}
    try:
        return json.loads(m.group(1))
    except json.JSONDecodeError:
        return {}


def analyse(log_path: str, onset_tick: int, torque_limit: float, tip_over: float) -> dict:
    """Read the log: detection tick, final state, fall, torque limits, torque after detection."""
    import can

    from hal.dbc import load_database
    from hal.protocol import FwState

    db = load_database()
    ids = {
        db.get_message_by_name(n).frame_id: n
        for n in ("FwStatus", "FwCounters", "MotorCmd_R", "MotorCmd_L", "TruthPose")
    }
    base = None
    detect_tick = None
    state = None
    fell = False
    out_of_limits = False
    torque_after_detect = 0
    last_status_tick = 0
    counters = (
        "FwCounters_CrcErrors",
        "FwCounters_SeqErrors",
        "FwCounters_Repeated",
        "FwCounters_Timeouts",
        "FwCounters_BadFrames",
        "FwCounters_SomeLost",
    )
    fc = db.get_message_by_name("FwCounters")
    mods = tuple(1 << fc.get_signal_by_name(c).length for c in counters)  # rolling counters (the DBC)
    wrap = 0
    prev16 = 0
    with can.LogReader(log_path) as reader:
        for msg in reader:
            name = ids.get(msg.arbitration_id)
            if name is None:
                continue
            d = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
            if name == "FwStatus":
                t16 = d["FwStatus_Tick"]
                if t16 < prev16:
                    wrap += 1 << 16
                prev16 = t16
                last_status_tick = wrap + t16
                state = d["FwStatus_State"]
                if detect_tick is None and last_status_tick >= onset_tick and state == FwState.FAULT:
                    detect_tick = last_status_tick
            elif name == "FwCounters":
                vals = tuple(d[c] for c in counters)
                if last_status_tick < onset_tick:
                    base = vals
                elif detect_tick is None and base is not None and any((v - b) % n for v, b, n in zip(vals, base, mods)):
                    detect_tick = last_status_tick
            elif name in ("MotorCmd_R", "MotorCmd_L"):
                tq = d[f"{name}_TorqueCmd"]
                if abs(tq) > torque_limit + 1e-3:
                    out_of_limits = True
                if (
                    detect_tick is not None
                    and d[f"{name}_Tick"] > (detect_tick & 0xFFFF)
                    and tq != 0.0
                    and state == FwState.FAULT
                ):
                    torque_after_detect += 1
            elif name == "TruthPose" and abs(d["TruthPose_Pitch"]) > tip_over:
                fell = True
    return {
        "detect_tick": detect_tick,
        "state": state,
        "fell": fell,
        "out_of_limits": out_of_limits,
        "torque_after_detect": torque_after_detect,
    }


def run_case(
    case: Case,
    scenario: str,
    seed: int = 0,
    out_root="runs/faults",
    bus="udp",
    onset_s: float | None = None,
    duration_s: float | None = None,
    drives=None,
    imu: str = DEFAULT_IMU,
) -> dict:
    """One fault case on one scenario, in lockstep over ``bus`` (as :func:`run_over_bus`); the row.
    ``onset_s`` / ``duration_s``: the fault's start and the run's length (default: the matrix's,
    :data:`ONSET` and :data:`DURATION`)."""
    from hal.protocol import FwState

    from .busrun import RunError, run_over_bus

    onset = ONSET[scenario] if onset_s is None else float(onset_s)
    dur = DURATION[scenario] if duration_s is None else float(duration_s)
    sc = replace(build(SCENARIO[scenario], seed=seed), duration_s=dur)
    rate = ControllerParams().rate_hz
    onset_tick = int(round(onset * rate))
    sim_args = ("--fault", f"{case.spec},at={onset:g}") if case.spec else ()
    tag = re.sub(r"[^a-z0-9]+", "-", f"{case.fault}-{case.severity}".lower()).strip("-")
    try:
        rec, info = run_over_bus(
            sc,
            "ndob-pitchref",
            bus=bus,
            out_dir=f"{out_root}/{scenario}-{tag}",
            sim_args=sim_args,
            drives=drives,
            imu=imu,
        )
    except RunError as e:  # no row from a record that is missing or incomplete: the run failed
        return {
            "fault": case.fault if case.spec else "none",
            "severity": case.severity,
            "scenario": scenario,
            "detected": None,
            "ticks_to_detect": None,
            "final_state": None,
            "fault_code": None,
            "fell": None,
            "torque_out_of_limits": None,
            "bad_frames_used": None,
            "record": "FAILED",
            "error": str(e),
            "spec": f"{case.spec},at={onset:g}" if case.spec else "",
            "sim_counts": {},
        }
    p = ControllerParams()
    a = analyse(info["log"]["candump"], onset_tick, p.torque_limit_nm, p.tip_over_rad)
    st = info.get("status") or {}
    sim_counts = parse_sim_faults(info.get("stderr_tail", {}).get("sim", ""))
    detected = a["detect_tick"] is not None
    if case.fault == "flood" and not detected and str(st.get("kernel_filter", "")).startswith("can_filters"):
        # on socketcan the firmware's CAN_RAW_FILTER accepts only the IDs it reads: the flood never
        # reached it, so there was nothing to detect (its counters stay still); not a miss
        detected = None
    if case.fault in ("corrupt", "duplicate", "replay", "delay"):
        e2e = st.get("e2e", {})
        classified = sum(
            d.get("wrong_crc", 0) + d.get("repeated", 0) + d.get("wrong_sequence", 0) + d.get("stale", 0)
            for d in e2e.values()
        )
        injected = sum(
            v for k, v in sim_counts.items() if k.endswith(("corrupted", "duplicated", "replayed", "delayed"))
        )
        # delayed frames still held back when the run ended were never sent
        injected -= sum(v for k, v in sim_counts.items() if k.endswith("/pending"))
        bad_used = max(0, injected - classified) if sim_counts else None
    elif case.fault in FRAME_LEVEL or case.fault in ("none", "silence"):
        bad_used = 0  # nothing bad was sent: frames were withheld, or unknown IDs (counted, ignored)
    else:
        bad_used = a["torque_after_detect"]
    state = st.get("state") or (FwState(a["state"]).name if a["state"] is not None else None)
    return {
        "fault": case.fault if case.spec else "none",
        "severity": case.severity,
        "scenario": scenario,
        "detected": detected if case.spec else None,
        "ticks_to_detect": (a["detect_tick"] - onset_tick) if detected else None,
        "final_state": state,
        "fault_code": st.get("fault"),
        "fell": a["fell"],
        "torque_out_of_limits": a["out_of_limits"],
        "bad_frames_used": bad_used,
        "record": "complete" if (info.get("record") or {}).get("complete") else "FAILED",
        "spec": f"{case.spec},at={onset:g}" if case.spec else "",
        "sim_counts": sim_counts,
    }
