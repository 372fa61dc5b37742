"""The simulator's side of a soak (``twip-sim --soak-s S``, run by ``twip soak``): scenarios back to
back on one bus, against one firmware that runs for hours, with random faults injected and cleared.

One *segment* is one scenario (the climb and the standstill on the ramp, in turn) on a fresh plant,
with one fault drawn from the fault grammar (sim_bus/faults.py: a kind and severity of the
``twip faults`` matrix, a random onset ``at`` and a random ``duration``, after which it is cleared).
The host (the scenario's DriveCmd) of every segment after the first starts with a reset: Enable 0
with FaultReset 1 for a few answers (FAULT -> READY, or BALANCING -> READY), then Enable 1 (READY ->
BALANCING on the first tick with fresh feedback). A segment ends

- when the firmware reports FAULT (its FwStatus): the host resets at once, on the next segment
  (the robot is picked up: a fresh plant);
- at the scenario's end: the host sends Enable 0 for a few answers (torque off), then the next
  segment starts;
- when the firmware stops (its STOPPED heartbeat): the soak is over.

Detection, per segment: after the fault's onset the firmware's FwCounters changed or it reported
FAULT (the ``twip faults`` definition). FwCounters are rolling counters (each the count modulo 2^8,
the DBC), so an event shows as a change however many came before; saturating counters stopped at
255 and hid every later event of an hours-long soak. The segments' summary is one ``{"soak": {...}}`` line on
stdout (``twip soak`` reads it); the frames sent per ID are the bus's, over the whole soak.
"""

from __future__ import annotations

import math
import random
from typing import Any

from .devices import ScenarioNode
from .faults import KINDS, parse_fault
from .scenarios import build
from .server import SimServer

SCENARIOS = ("ramp-climb", "ramp-standstill")
RESET_ANSWERS = 10  # answers with Enable 0 + FaultReset 1 (the first is an E2E resync: ignored)
DISABLE_ANSWERS = 5  # answers with Enable 0 at a scenario's end
#: the faults a segment draws from: the kinds and severities of ``twip faults`` (tools/fault_matrix.py)
FAULT_MENU = (
    "drop:msg=feedback,rate=0.05",
    "drop:msg=feedback,rate=0.2",
    "drop:msg=feedback,rate=0.01,burst=10",
    "delay:msg=ImuMotion,ticks=1,rate=0.1",
    "delay:msg=motorfb,ticks=3,rate=0.1",
    "duplicate:msg=feedback,rate=0.1",
    "duplicate:msg=feedback,rate=0.5",
    "replay:msg=feedback,rate=0.05,age=5",
    "replay:msg=feedback,rate=0.2,age=40",
    "corrupt:msg=feedback,rate=0.05,bits=1",
    "corrupt:msg=feedback,rate=0.2,bits=4",
    "stuck:msg=ImuMotion",
    "stuck:msg=MotorFb_R",
    "silence:node=IMU",
    "silence:node=DRV_R",
    "silence:node=HOST",
    "flood:id=0x001,rate=5",
    "flood:id=0x001,rate=40",
    "imu-bias:rad=0.03",
    "imu-bias:rad=0.1",
    "encoder-stuck:side=R",
    "driver-dead:side=L",
)


def draw_fault(rng: random.Random, duration_s: float) -> tuple[str, float]:
    """One fault spec for a segment of ``duration_s`` s: (spec with at/duration/seed, onset in s)."""
    base = rng.choice(FAULT_MENU)
    at = round(rng.uniform(3.0, max(3.5, duration_s - 5.0)), 3)
    dur = round(math.exp(rng.uniform(math.log(0.01), math.log(2.0))), 3)  # 10 ms to 2 s, log-uniform
    spec = f"{base},at={at:g},duration={dur:g},seed={rng.randrange(1 << 16)}"
    parse_fault(spec)  # the grammar's own check: a bad draw is a bug here
    return spec, at


class SoakHost(ScenarioNode):
    """The scenario's host with a reset at the start and Enable 0 at the end (see the module doc)."""

    __slots__ = ("reset_left", "disable")

    def __init__(self, *args: Any, reset: bool = False, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self.reset_left = RESET_ANSWERS if reset else 0
        self.disable = False

    def send_drive(self, send, t_s: float, always: bool = False) -> None:
        if self.reset_left > 0 or self.disable:
            reset = 1 if self.reset_left > 0 else 0
            if self.reset_left > 0:
                self.reset_left -= 1
                if self.reset_left == 0:
                    self._next_drive_s = -math.inf  # Enable 1 on the next answer
                    self._sent_v = math.nan
            send(self._drive.encode(self.mode, False, False, 0.0, 0.0, bool(reset)))  # Enable 0
            return
        super().send_drive(send, t_s, always)


class SoakServer(SimServer):
    """One segment: a :class:`SimServer` that also reads the firmware's FwStatus and FwCounters."""

    __slots__ = (
        "end_s",
        "onset_s",
        "disable_left",
        "armed_seen",
        "balanced",
        "fw_fault",
        "detected",
        "pre_counters",
        "_fw_status",
        "_fw_counters",
        "_id_fw_status",
        "_id_fw_counters",
        "_fault_state",
        "_balancing_state",
        "_ready_state",
    )

    def __init__(self, scenario, bus, *, onset_s: float, reset: bool, **kw: Any) -> None:
        super().__init__(scenario, bus, **kw)
        old = self.host
        self.host = SoakHost(scenario, self.codecs, old.drive_period_s, old.enable_edge, reset=reset)
        self.end_s = scenario.duration_s
        self.onset_s = onset_s
        self.disable_left = -1
        self.armed_seen = False
        self.balanced = False  # the firmware reported BALANCING during this segment
        self.fw_fault = None
        self.detected = False
        self.pre_counters = None
        c = self.codecs
        self._fw_status, self._fw_counters = c["FwStatus"], c["FwCounters"]
        self._id_fw_status, self._id_fw_counters = self._fw_status.frame_id, self._fw_counters.frame_id
        from hal.protocol import FwState

        self._fault_state, self._balancing_state = int(FwState["FAULT"]), int(FwState["BALANCING"])
        self._ready_state = int(FwState["READY"])
        nb = self.bus
        extra = {self._id_fw_status, self._id_fw_counters}
        nb.ignore_ids = nb.ignore_ids - extra
        nb.set_read_ids((nb.read_ids or frozenset()) | extra)

    def _on_sync(self, tick: int, period_us: int, now: float, t_rx: float | None = None) -> None:
        super()._on_sync(tick, period_us, now, t_rx)
        if self.disable_left < 0 and self._t_s >= self.end_s:
            self.host.disable = True
            self.disable_left = DISABLE_ANSWERS
        elif self.disable_left > 0:
            self.disable_left -= 1
            if self.disable_left == 0:
                self.request_stop("segment-end")

    def _take(self, msg) -> str:
        aid = msg.arbitration_id
        if (aid == self._id_fw_status or aid == self._id_fw_counters) and len(msg.data) == 8 and not msg.is_extended_id:
            self.stats.frames_received += 1
            if aid == self._id_fw_status:
                state, fault = self._fw_status.decode(msg.data)[:2]
                if state == self._balancing_state:
                    self.balanced = True
                if state == self._balancing_state or state == self._ready_state:
                    self.armed_seen = True  # past the reset: a FAULT from now on is this segment's
                elif state == self._fault_state and self.armed_seen and self.fw_fault is None:
                    self.fw_fault = int(fault)
                    if self._t_s >= self.onset_s:
                        self.detected = True
                    self.request_stop("fw-fault")
            else:
                counters = tuple(self._fw_counters.decode(msg.data)[:6])
                if self._t_s < self.onset_s or self.pre_counters is None:
                    self.pre_counters = counters
                elif counters != self.pre_counters:
                    self.detected = True
            return ""
        return super()._take(msg)


class Soak:
    """Segments back to back until the firmware stops (or a stop is requested)."""

    def __init__(self, bus, soak_s: float, seed: int, server_kw: dict, log=None) -> None:
        self.bus = bus
        self.soak_s = float(soak_s)
        self.rng = random.Random(seed)
        self.server_kw = server_kw
        self.log = log
        self.server: SoakServer | None = None
        self.stop_reason = ""
        self.segments: list[dict] = []

    @property
    def stats(self):
        """The current (or last) segment's counters; the bus's frame counts cover the whole soak."""
        from .server import SimStats

        return self.server.stats if self.server is not None else SimStats()

    serial_imu = None  # the soak runs the twip IMU on CAN (sim_bus/main.py asks)

    def request_stop(self, reason: str = "stop requested") -> None:
        self.stop_reason = reason
        if self.server is not None:
            self.server.request_stop(reason)

    def run(self):
        from hal.protocol import fault_text

        n = 0
        sim_s = 0.0
        while not self.stop_reason:
            name = SCENARIOS[n % 2]
            sc = build(name, seed=self.rng.randrange(1 << 16))
            spec, onset = draw_fault(self.rng, sc.duration_s)
            self.server = server = SoakServer(sc, self.bus, onset_s=onset, reset=n > 0, faults=[spec], **self.server_kw)
            if self.stop_reason:
                server.request_stop(self.stop_reason)
            stats = server.run()
            action = KINDS[spec.split(":", 1)[0]][2]  # the injector's action counter, e.g. "dropped"
            acted = sum(int(c.get(action, 0)) for c in (stats.faults or {}).values())
            seg = {
                "scenario": name,
                "fault": spec,
                "end": stats.exit_reason,
                "sim_s": round(server._t_s, 3),
                "injected": acted > 0,
                "actions": acted,
                "onset_reached": server._t_s >= onset,
                "detected": server.detected,
                "balanced": server.balanced,
                "fw_fault": None if server.fw_fault is None else fault_text(server.fw_fault),
            }
            self.segments.append(seg)
            sim_s += server._t_s
            n += 1
            if stats.exit_reason not in ("segment-end", "fw-fault"):
                break
        return self.stats

    def summary(self) -> dict:
        segs = self.segments
        injected = [s for s in segs if s["injected"]]
        return {
            "segments": len(segs),
            "sim_s": round(sum(s["sim_s"] for s in segs), 3),
            "faults_injected": len(injected),
            "faults_detected": sum(1 for s in injected if s["detected"]),
            "fw_faults": sum(1 for s in segs if s["fw_fault"]),
            "resets": sum(1 for s in segs[1:]),  # every segment after the first starts with a reset
            "resets_after_fault": sum(1 for s in segs[:-1] if s["fw_fault"]),
            "undetected": [s["fault"] for s in injected if not s["detected"]],
            "by_fault": _by_fault(segs),
            "segments_list": segs,
        }


def _by_fault(segs) -> dict:
    out: dict[str, dict] = {}
    for s in segs:
        k = s["fault"].split(",at=")[0]
        d = out.setdefault(k, {"segments": 0, "injected": 0, "detected": 0, "fw_faults": 0})
        d["segments"] += 1
        d["injected"] += int(s["injected"])
        d["detected"] += int(s["injected"] and s["detected"])
        d["fw_faults"] += int(bool(s["fw_fault"]))
    return out
