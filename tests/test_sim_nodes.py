"""sim_bus.devices, sim_bus.server / twip-sim: the simulator's side of docs/bus-protocol.md.

A fake firmware in the test (hal codecs + E2E) drives a SimServer over python-can's ``virtual``
interface (server in a thread), and ``python -m sim_bus.main`` over udp_multicast in a child
process. The truth the server reports is checked against direct stepping of Plant + Sensors.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

from hal.bus import BusConfig, open_node_bus, unique_udp_channel
from hal.codec import CodecSet
from hal.e2e import E2EChecker, E2EProtector, E2EStatus
from sim_bus import main as sim_main
from sim_bus.devices import FAULT_WATCHDOG, MotorDriverNode, ScenarioNode, TruthNode, make_codecs, wrap_int24
from sim_bus.plant import Plant, PlantParams, dynamics_terms, input_matrix
from sim_bus.scenarios import Command, PayloadEvent, Scenario, build
from sim_bus.sensors import SensorParams, Sensors
from sim_bus.server import LOCKSTEP_STALL_S, SimServer
from sim_bus.terrain import Terrain
from sim_bus.world import payload_of

REPO = Path(__file__).resolve().parent.parent
C = CodecSet.from_dbc()  # the fake firmware's codecs (the server compiles its own)
ID = {c.name: c.frame_id for c in C}
DT = 0.002
PERIOD_US = 2000
DRIVE_TICKS = 10  # DriveCmd's 20 ms cycle in 2 ms ticks
N_TICKS = 200
BAD_CRC_TICK = 100
REPEAT_TICKS = (50, 120)
SIM_HEARTBEATS = {ID[f"Heartbeat_{n}"] for n in ("DRV_R", "DRV_L", "IMU", "SIM", "HOST")}
DEVICE_HEARTBEATS = {ID["Heartbeat_DRV_R"], ID["Heartbeat_DRV_L"], ID["Heartbeat_IMU"]}
FW_TX = [ID["Sync"], ID["MotorCmd_R"], ID["MotorCmd_L"], ID["Heartbeat_FW"]]

# A short world that exercises everything in 0.4 s: the robot starts inside a slope blend, carries
# a payload from t = 0 that is taken off at 0.25 s, and the command changes at 0.2 s.
SCENARIO = Scenario(
    name="test",
    figure="",
    description="test",
    duration_s=1.0,
    terrain=((-1.0, 0.0), (0.02, 6.0)),
    commands=(Command(0.0, 0.5), Command(0.2, 0.0, 0.3)),
    payload_events=(PayloadEvent(0.0, 2.0, forward_m=0.1, height_m=0.3), PayloadEvent(0.25, 0.0)),
    seed=7,
)


def virtual_cfg() -> BusConfig:
    return BusConfig("virtual", f"twip-sim-test-{uuid.uuid4().hex}")


# --------------------------------------------------------------------------------------------------
# the fake firmware


class FakeFw:
    """Sync + E2E MotorCmd sender; collects each tick's answers (until TruthDist of that tick)."""

    def __init__(self, bus) -> None:
        self.bus = bus
        self.tx_r = E2EProtector(C["MotorCmd_R"])
        self.tx_l = E2EProtector(C["MotorCmd_L"])
        self.heartbeats: list[tuple[int, int]] = []  # (frame id, state)
        self.other: list[tuple[int, bytes]] = []  # frames outside a tick's answer (MotorStatus, ...)

    def recv(self, timeout: float):
        m = self.bus.recv(timeout)
        if m is not None and m.arbitration_id in SIM_HEARTBEATS:
            self.heartbeats.append((m.arbitration_id, m.data[0]))
        return m

    def wait_devices(self, timeout: float = 10.0) -> None:
        seen: set[int] = set()
        end = time.monotonic() + timeout
        while not DEVICE_HEARTBEATS <= seen:
            m = self.recv(max(0.0, end - time.monotonic()))
            assert m is not None, f"no device heartbeats within {timeout} s (seen {seen})"
            if m.arbitration_id in DEVICE_HEARTBEATS:
                assert m.data[0] == 127  # pre-operational until the first Sync
                seen.add(m.arbitration_id)

    def sync(self, k: int, timeout: float = 2.0, retries: int = 0) -> list[tuple[int, bytes]]:
        """Send Sync(k), return the answer frames up to and including TruthDist(k)."""
        for _attempt in range(retries + 1):
            self.bus.send(C["Sync"].encode(k, PERIOD_US))
            out: list[tuple[int, bytes]] = []
            end = time.monotonic() + timeout
            while True:
                m = self.recv(max(0.0, end - time.monotonic()))
                if m is None:
                    break
                aid = m.arbitration_id
                if aid in SIM_HEARTBEATS:
                    continue
                out.append((aid, bytes(m.data)))
                if aid == ID["TruthDist"] and C["TruthDist"].decode(m.data)[3] == k & 0xFFFF:
                    return out
        raise AssertionError(f"no complete answer to Sync({k})")

    def command(
        self, k: int, tau_r: float, tau_l: float, bad_crc_r: bool = False, mode: int = 1
    ) -> tuple[float, float]:
        """Send MotorCmd_R/L for tick k; returns the torques as the wire carries them."""
        got = []
        for codec, tx, tau, bad in (
            (C["MotorCmd_R"], self.tx_r, tau_r, bad_crc_r),
            (C["MotorCmd_L"], self.tx_l, tau_l, False),
        ):
            msg = codec.encode(0, 0, mode, tau, k & 0xFFFF)
            tx.protect(msg.data)
            if bad:
                msg.data[0] ^= 0x5A
            got.append(codec.decode(msg.data)[3])
            self.bus.send(msg)
        return got[0], got[1]

    def stop(self) -> None:
        self.bus.send(C["Heartbeat_FW"].encode(4, 0))


def frames_of(answer, name):
    return [d for aid, d in answer if aid == ID[name]]


def one(answer, name) -> bytes:
    got = frames_of(answer, name)
    assert len(got) == 1, f"{name}: {len(got)} frames in the answer"
    return got[0]


def control(answer) -> tuple[float, float]:
    """The fake firmware's torques: a PD on the IMU pitch plus a small yaw difference."""
    _, _, _, pitch, rate, _, _ = C["ImuMotion"].decode(one(answer, "ImuMotion"))
    u = max(-10.0, min(10.0, 40.0 * pitch + 4.0 * rate))
    return 0.5 * u + 0.05, 0.5 * u - 0.05


class ServerThread:
    """A SimServer on its own bus, run() in a thread; ``stats``/``error`` once it has returned."""

    def __init__(self, scenario: Scenario, cfg: BusConfig, **kw) -> None:
        self.bus = open_node_bus(cfg)
        self.server = SimServer(scenario, self.bus, **kw)
        self.stats = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            self.stats = self.server.run()
        except BaseException as exc:  # noqa: BLE001 - reported by join()
            self.error = exc

    def join(self, timeout: float = 5.0):
        self.thread.join(timeout)
        alive = self.thread.is_alive()
        if alive:
            self.server.request_stop("test timeout")
            self.thread.join(5.0)
        self.bus.shutdown()
        assert not alive, "server did not exit"
        if self.error is not None:
            raise self.error
        return self.stats


def lockstep_run(
    scenario: Scenario = SCENARIO, n: int = N_TICKS, bad_crc_tick: int | None = BAD_CRC_TICK, repeats=(), **kw
):
    """One lockstep run: returns (answers per tick, repeated answers, wire torques, fw, stats, server)."""
    cfg = virtual_cfg()
    srv = ServerThread(scenario, cfg, **kw)
    try:
        with open_node_bus(cfg, tx_ids=FW_TX) as bus:
            fw = FakeFw(bus)
            fw.wait_devices()
            answers, again, torques = [], {}, []
            for k in range(n):
                ans = fw.sync(k)
                if k in repeats:
                    again[k] = fw.sync(k)
                answers.append(ans)
                torques.append(fw.command(k, *control(ans), bad_crc_r=(k == bad_crc_tick)))
            fw.stop()
            stats = srv.join()
            # after FW's State 4 every simulated node says STOPPED
            end = time.monotonic() + 1.0
            while {a for a, s in fw.heartbeats if s == 4} != SIM_HEARTBEATS and time.monotonic() < end:
                fw.recv(0.05)
    finally:
        if srv.thread.is_alive():
            srv.join()
    return answers, again, torques, fw, stats, srv.server


@pytest.fixture(scope="module")
def run_a():
    return lockstep_run()


# --------------------------------------------------------------------------------------------------
# the reference: direct stepping of Plant + Sensors (the order of tools/inprocess.py)


def direct_stepping(sc: Scenario, applied_torques, n: int):
    """Per tick: payload events due, sample, then the torques act over [t_k, t_k+1]."""
    plant = Plant(PlantParams(friction_enabled=sc.friction, physics_rate_hz=2000), Terrain.from_segments(sc.terrain))
    plant.reset()
    sensors = Sensors(SensorParams(), seed=sc.seed)
    events = sorted(sc.payload_events, key=lambda e: e.t_s)
    ev_i = 0
    out = []
    for k in range(n):
        t = k * DT
        while ev_i < len(events) and events[ev_i].t_s <= t + 1e-9:
            plant.set_payload(payload_of(events[ev_i]))
            ev_i += 1
        m = sensors.sample(plant)
        out.append(expected_frames(plant, m, k))
        plant.command_torque(*applied_torques[k])
        plant.advance(DT)
    return out


def expected_frames(plant: Plant, m, k: int) -> dict:
    psi = (plant.psi_rad + math.pi) % (2 * math.pi) - math.pi
    e = {
        "TruthPose": bytes(C["TruthPose"].encode(plant.x_m, plant.theta_rad, psi).data),
        "TruthVel": bytes(C["TruthVel"].encode(plant.v_mps, plant.theta_rate_rps, plant.yaw_rate_rps, k & 0xFFFF).data),
        "TruthTerrain": bytes(
            C["TruthTerrain"].encode(plant.alpha_rad, plant.s_m, plant.terrain.height_m(plant.s_m)).data
        ),
        "TruthTorque": bytes(
            C["TruthTorque"].encode(plant.tau_r_applied_nm, plant.tau_l_applied_nm, k * PERIOD_US).data
        ),
        "MotorFb_R": (wrap_int24(m.enc_r_counts), m.wheel_vel_r_rps),
        "MotorFb_L": (wrap_int24(m.enc_l_counts), m.wheel_vel_l_rps),
        "ImuMotion": (m.imu_pitch_rad, m.imu_pitch_rate_rps, m.imu_yaw_rate_rps),
        "ImuAccel": (m.imu_acc_x_mps2, m.imu_acc_z_mps2),
        "dist": true_disturbance(plant),
    }
    return e


def true_disturbance(plant: Plant):
    """D = M0 q'' + c0 + G0 - B tau (flat, no payload), from the plant module's own dynamics_terms."""
    p = plant.params
    q = (plant.v_mps, plant.theta_rate_rps, plant.yaw_rate_rps)
    qdd = (plant.xdd_mps2, plant.thetadd_rps2, plant.psidd_rps2)
    mm, cc, gg = dynamics_terms(p, plant.theta_rad, plant.psi_rad, 0.0, *q)
    b = input_matrix(p)
    tau = (plant.tau_r_applied_nm, plant.tau_l_applied_nm)
    return tuple(
        sum(mm[i][j] * qdd[j] for j in range(3)) + cc[i] + gg[i] - b[i][0] * tau[0] - b[i][1] * tau[1] for i in range(3)
    )


def applied(torques, bad_crc_tick=BAD_CRC_TICK):
    """The torques the drivers hold: the bad-CRC MotorCmd_R is ignored (R keeps the last good)."""
    out = []
    for k, (tr, tl) in enumerate(torques):
        if k == bad_crc_tick:
            tr = out[-1][0]
        out.append((tr, tl))
    return out


def payload_bits(data: bytes) -> tuple:
    """An E2E frame without its CRC and alive counter."""
    return data[1] & 0xF0, data[2:]


def encoded(name: str, *vals) -> bytes:
    codec = C[name]
    return bytes(codec.encode(*vals).data)


# --------------------------------------------------------------------------------------------------
# lockstep over the virtual bus


def test_answers_carry_the_right_ticks_in_protocol_order(run_a):
    answers, _, _, _, stats, _ = run_a
    assert stats.exit_reason == "fw-stopped" and stats.ticks == N_TICKS
    for k, ans in enumerate(answers):
        names = [C[aid].name for aid, _ in ans]
        every5 = k % 5 == 0
        drive = ["DriveCmd"] if k % DRIVE_TICKS == 0 else []  # its 20 ms cycle (the change at 0.2 s is on it)
        expect = (
            drive
            + ["MotorFb_R", "MotorFb_L", "ImuMotion"]
            + (["ImuAccel"] if every5 else [])
            + (["MotorStatus_R", "MotorStatus_L"] if every5 else [])
            + ["TruthPose", "TruthVel", "TruthTerrain", "TruthTorque", "TruthDist"]
        )
        assert names == expect, k
        assert C["MotorFb_R"].decode(one(ans, "MotorFb_R"))[5] == k & 0xFF
        assert C["MotorFb_L"].decode(one(ans, "MotorFb_L"))[5] == k & 0xFF
        assert C["ImuMotion"].decode(one(ans, "ImuMotion"))[6] == k & 0xFF
        if k % 5 == 0:
            assert C["MotorStatus_R"].decode(one(ans, "MotorStatus_R"))[4] == k
        assert C["TruthVel"].decode(one(ans, "TruthVel"))[3] == k
        assert C["TruthDist"].decode(one(ans, "TruthDist"))[3] == k
        assert C["TruthTorque"].decode(one(ans, "TruthTorque"))[2] == k * PERIOD_US


def test_e2e_frames_are_valid_with_consecutive_alive_counters(run_a):
    answers = run_a[0]
    for name in ("DriveCmd", "MotorFb_R", "MotorFb_L", "ImuMotion", "ImuAccel"):
        chk = E2EChecker(C[name])
        sts = [chk.check(d) for ans in answers for d in frames_of(ans, name)]
        assert sts[0] == E2EStatus.INITIAL and set(sts[1:]) == {E2EStatus.OK}, name


def test_drive_commands_follow_the_scenario(run_a):
    sent = [k for k, ans in enumerate(run_a[0]) if frames_of(ans, "DriveCmd")]
    assert sent == list(range(0, N_TICKS, DRIVE_TICKS))  # the DBC's 20 ms cycle
    rx = E2EChecker(C["DriveCmd"])
    for k in sent:
        data = one(run_a[0][k], "DriveCmd")
        assert rx.check(data) in (E2EStatus.INITIAL, E2EStatus.OK)  # consecutive alive counters
        _, _, mode, enable, estop, v, w, reset = C["DriveCmd"].decode(data)
        cmd = SCENARIO.command_at(k * DT)
        assert (mode, enable, estop, reset) == (0, 1, 0, 0)
        assert v == pytest.approx(cmd.v_ref_mps) and w == pytest.approx(cmd.yaw_rate_ref_rps)


def test_drive_command_goes_out_on_change_between_cycles():
    """Cycle-and-on-change: a command change off the 20 ms grid is sent on the tick it takes effect
    (as tools/inprocess applies it), and the cycle restarts from there; drive_period_s=0: every Sync."""
    sc = Scenario(
        name="t",
        figure="",
        description="",
        duration_s=1.0,
        terrain=((-1.0, 0.0),),
        commands=(Command(0.0, 0.0), Command(0.013, 0.4)),
        seed=1,
    )
    sent = []
    node = ScenarioNode(sc)
    plant = Plant(PlantParams())
    for k in range(40):
        node.update(plant, k * DT)
        node.send_drive(lambda m, k=k: sent.append((k, C["DriveCmd"].decode(m.data)[5])), k * DT)
    # 0.013 s falls in tick 7 (t_7 = 0.014 s is the first tick at or after it)
    assert [k for k, _ in sent] == [0, 7, 17, 27, 37]
    assert [v for _, v in sent] == [0.0, pytest.approx(0.4), pytest.approx(0.4), pytest.approx(0.4), pytest.approx(0.4)]
    every = []
    node = ScenarioNode(sc, drive_period_s=0.0)
    for k in range(5):
        node.update(plant, k * DT)
        node.send_drive(lambda m, k=k: every.append(k), k * DT)
    assert every == [0, 1, 2, 3, 4]
    with pytest.raises(ValueError, match="drive_period_s"):
        ScenarioNode(sc, drive_period_s=-1.0)


def test_truth_and_feedback_equal_direct_stepping(run_a):
    """Plant + Sensors stepped directly with the drivers' torques give the same frames, bit for bit."""
    answers, _, torques, _, _, _ = run_a
    ref = direct_stepping(SCENARIO, applied(torques), N_TICKS)
    for k, (ans, e) in enumerate(zip(answers, ref)):
        for name in ("TruthPose", "TruthVel", "TruthTerrain", "TruthTorque"):
            assert one(ans, name) == e[name], (k, name)
        state = 0 if k == 0 else 1  # torque mode once the first MotorCmd arrived
        for side in "RL":
            name = f"MotorFb_{side}"
            assert payload_bits(one(ans, name)) == payload_bits(encoded(name, 0, 0, state, *e[name], k & 0xFF)), (
                k,
                name,
            )
        assert payload_bits(one(ans, "ImuMotion")) == payload_bits(
            encoded("ImuMotion", 0, 0, 0, *e["ImuMotion"], k & 0xFF)
        ), k
        if k % 5 == 0:
            ax, az = e["ImuAccel"]
            assert payload_bits(one(ans, "ImuAccel")) == payload_bits(encoded("ImuAccel", 0, 0, ax, 0.0, az, 0.0)), k
        d = C["TruthDist"].decode(one(ans, "TruthDist"))[:3]
        assert d == pytest.approx(e["dist"], abs=0.0051), k
        if k % 5 == 0:
            tm = C["MotorStatus_R"].decode(one(ans, "MotorStatus_R"))[0]
            assert tm == C["TruthTorque"].decode(one(ans, "TruthTorque"))[0]
    # the run did something: the payload and the slope moved the robot
    x_end = C["TruthPose"].decode(one(answers[-1], "TruthPose"))[0]
    assert x_end != 0.0


def test_bad_crc_motor_cmd_is_not_applied_and_counted(run_a):
    answers, _, torques, _, stats, server = run_a
    assert server.drv_r.bad_frames == 1 and server.drv_r.checker.counts[E2EStatus.WRONG_CRC] == 1
    assert server.drv_l.bad_frames == 0 and stats.bad_frames == 1
    # the next good frame skipped one alive value: accepted as OK_SOME_LOST
    assert server.drv_r.checker.counts[E2EStatus.OK_SOME_LOST] == 1
    assert server.drv_r.good_frames == N_TICKS - 1
    # direct stepping with the bad torque applied instead differs from what the server did
    wrong = applied(torques, bad_crc_tick=None)
    assert wrong[BAD_CRC_TICK][0] != applied(torques)[BAD_CRC_TICK][0]
    ref_wrong = direct_stepping(SCENARIO, wrong, BAD_CRC_TICK + 2)
    assert one(answers[BAD_CRC_TICK + 1], "TruthTorque") != ref_wrong[BAD_CRC_TICK + 1]["TruthTorque"]


def test_lockstep_runs_are_reproducible(run_a):
    answers_b = lockstep_run()[0]
    assert answers_b == run_a[0]


def test_repeated_sync_is_answered_again_without_advancing(run_a):
    answers, again, _, _, stats, server = lockstep_run(repeats=REPEAT_TICKS)
    assert stats.repeats == len(REPEAT_TICKS) and stats.ticks == N_TICKS
    for k in REPEAT_TICKS:
        # DriveCmd is the host's, on its own cycle: a repeated Sync is answered by the devices only
        first = [(a, d) for a, d in answers[k] if a != ID["DriveCmd"]]
        second = again[k]
        assert [a for a, _ in first] == [a for a, _ in second]
        for (aid, d1), (_, d2) in zip(first, second):
            if C[aid].has_e2e:
                assert payload_bits(d1) == payload_bits(d2) and d1[1] & 0x0F != d2[1] & 0x0F
            else:
                assert d1 == d2
    # the physics did not advance on the repeats: every tick equals the run without them
    for k, (ans, ref) in enumerate(zip(answers, run_a[0])):
        for (aid, d1), (_, d2) in zip(ans, ref):
            if C[aid].has_e2e:
                assert payload_bits(d1) == payload_bits(d2), (k, C[aid].name)
            else:
                assert d1 == d2, (k, C[aid].name)


def test_GIVEN_an_external_host_in_lockstep_THEN_the_answers_on_its_grid_wait_for_its_DriveCmd():
    """--host external, lockstep: the answer to a Sync on the DriveCmd grid (k % 10 == 0) comes
    after the host's DriveCmd (so the firmware has it in that tick: deterministic runs), a Sync off
    the grid at once; the host's STOPPED heartbeat ends the waiting, its next DriveCmd starts it
    again, and a host silent for HOST_GATE_S is answered without (counted)."""
    from hal.drivecmd import DriveCmdTx, HostHeartbeatTx
    from sim_bus.server import HOST_GATE_S

    cfg = virtual_cfg()
    srv = ServerThread(SCENARIO, cfg, host_external=True)
    host_bus = open_node_bus(cfg)
    hc = CodecSet.from_dbc()
    drive, hb = DriveCmdTx(hc), HostHeartbeatTx(hc)

    def drive_cmd():
        host_bus.send(drive.encode(1, False, False, 0.0, 0.0, False))

    def held(k: int, wait_s: float = 0.3) -> bool:
        """Sync(k) sent: True when its answer has not come within wait_s."""
        fw.bus.send(C["Sync"].encode(k, PERIOD_US))
        end = time.monotonic() + wait_s
        while (m := fw.recv(max(0.0, end - time.monotonic()))) is not None:
            if m.arbitration_id == ID["TruthDist"] and C["TruthDist"].decode(m.data)[3] == k:
                return False
        return True

    def answered(k: int, timeout: float = 5.0) -> float:
        """Wait for the answer to the Sync(k) already sent; the wall time it took, in s."""
        t0 = time.monotonic()
        end = t0 + timeout
        while (m := fw.recv(max(0.0, end - time.monotonic()))) is not None:
            if m.arbitration_id == ID["TruthDist"] and C["TruthDist"].decode(m.data)[3] == k:
                return time.monotonic() - t0
        raise AssertionError(f"no answer to Sync({k})")

    try:
        with open_node_bus(cfg, tx_ids=FW_TX) as bus:
            fw = FakeFw(bus)
            fw.wait_devices()
            assert held(0), "Sync(0) on the grid was answered before the host's DriveCmd"
            drive_cmd()
            answered(0)
            for k in range(1, DRIVE_TICKS):  # off the grid: answered at once, no DriveCmd needed
                assert not held(k, 5.0)
                fw.command(k, 0.0, 0.0)
            assert held(DRIVE_TICKS)
            host_bus.send(hb.encode(4))  # twip host ends: STOPPED
            answered(DRIVE_TICKS)
            assert not held(2 * DRIVE_TICKS, 5.0), "a stopped host is not waited for"
            drive_cmd()  # back: waited for again
            assert held(3 * DRIVE_TICKS)
            drive_cmd()
            answered(3 * DRIVE_TICKS)
            # a host gone silent: answered without it after HOST_GATE_S (a lower bound: a loaded
            # machine only answers later), then not waited for
            fw.bus.send(C["Sync"].encode(4 * DRIVE_TICKS, PERIOD_US))
            assert answered(4 * DRIVE_TICKS) >= HOST_GATE_S - 0.05
            assert not held(5 * DRIVE_TICKS, 5.0)
            fw.stop()
            stats = srv.join()
    finally:
        host_bus.shutdown()
        if srv.thread.is_alive():
            srv.join()
    assert (stats.host_gated, stats.host_gate_timeouts) == (3, 1)


def test_truth_dist_is_zero_for_the_nominal_robot():
    """Flat ground, no payload, no friction: the plant is the nominal model; D is the motor lag's
    part only, which is zero with equal commanded and applied torques (here: no torque)."""
    sc = build("payload-longitudinal", payload_kg=0.0, friction=False, seed=1)
    answers, _, _, _, stats, _ = lockstep_run(sc, n=30, bad_crc_tick=None)
    for ans in answers:
        assert C["TruthDist"].decode(one(ans, "TruthDist"))[:3] == pytest.approx([0.0, 0.0, 0.0], abs=0.011)


def test_lockstep_watchdog_counts_sim_time():
    # Syncs keep coming but the commands stop: the drives trip after 0.1 s of sim time (50 ticks)
    cfg = virtual_cfg()
    srv = ServerThread(SCENARIO, cfg, watchdog_s=0.1)
    try:
        with open_node_bus(cfg, tx_ids=FW_TX) as bus:
            fw = FakeFw(bus)
            fw.wait_devices()
            for k in range(5):
                fw.sync(k)
                fw.command(k, 1.0, 1.0)
            states = []
            for k in range(5, 70):
                ans = fw.sync(k)
                states.append(C["MotorFb_R"].decode(one(ans, "MotorFb_R"))[2])
            first_trip = 5 + states.index(2)
            assert 53 <= first_trip <= 56, first_trip  # last command acted at tick 4 (t = 8 ms)
            fw.stop()
            srv.join()
    finally:
        if srv.thread.is_alive():
            srv.join()


def test_watchdog_drops_torque_and_reports_it():
    cfg = virtual_cfg()
    srv = ServerThread(SCENARIO, cfg, watchdog_s=0.1)
    try:
        with open_node_bus(cfg, tx_ids=FW_TX) as bus:
            fw = FakeFw(bus)
            fw.wait_devices()
            for k in range(10):
                fw.sync(k)
                fw.command(k, 1.0, 1.0)
            t_last = time.monotonic()
            status = []  # (t, id, faults) of MotorStatus sent without Sync

            # lockstep: the watchdog clock is sim time, and runs on with the wall clock once no
            # Sync has come for LOCKSTEP_STALL_S (a dead firmware): trip at 1.0 + 0.1 s
            # watched until each side reported the trip three times (a loaded machine may take
            # longer than the idle one's 1.35 s: how long is not asserted)
            def tripped_of(side):
                return [s for s in status if s[2] & FAULT_WATCHDOG and s[1] == ID[side]]

            while time.monotonic() - t_last < LOCKSTEP_STALL_S + 30.0:
                m = fw.recv(0.05)
                if m is not None and m.arbitration_id in (ID["MotorStatus_R"], ID["MotorStatus_L"]):
                    status.append((time.monotonic() - t_last, m.arbitration_id, C[m.arbitration_id].decode(m.data)[1]))
                if len(tripped_of("MotorStatus_R")) >= 3 and len(tripped_of("MotorStatus_L")) >= 3:
                    break
            tripped = [s for s in status if s[2] & FAULT_WATCHDOG]
            assert {s[1] for s in tripped} == {ID["MotorStatus_R"], ID["MotorStatus_L"]}
            # not before 1.1 s of silence: the stall clock starts at the last Sync, which comes
            # before t_last (the last command) by up to one answer's round trip here (< 50 ms)
            assert min(s[0] for s in tripped) >= LOCKSTEP_STALL_S + 0.05
            # reported on and on while tripped (20 Hz of wall time)
            assert len(tripped_of("MotorStatus_R")) >= 3 and len(tripped_of("MotorStatus_L")) >= 3
            assert srv.server.drv_r.torque_nm == 0.0 and srv.server.drv_r.trips == 1
            for k in range(10, 20):
                ans = fw.sync(k)
                for side in "RL":
                    assert C[f"MotorFb_{side}"].decode(one(ans, f"MotorFb_{side}"))[2] == 2
                    # (the 20 Hz status may interleave with the tick's answer: take the tick's own, last)
                    if k % 5 == 0:
                        assert (
                            C[f"MotorStatus_{side}"].decode(frames_of(ans, f"MotorStatus_{side}")[-1])[1]
                            & FAULT_WATCHDOG
                        )
            tr, tl, _ = C["TruthTorque"].decode(one(ans, "TruthTorque"))
            assert tr == 0.0 and tl == 0.0  # 10 ticks of zero command: e^-10 of the 2 ms lag is left
            # a new command re-arms it
            fw.command(19, 0.5, 0.5)
            ans = fw.sync(20)
            assert C["MotorFb_R"].decode(one(ans, "MotorFb_R"))[2] == 1
            assert C["MotorStatus_R"].decode(one(ans, "MotorStatus_R"))[1] == 0
            fw.stop()
            stats = srv.join()
            assert stats.exit_reason == "fw-stopped"
    finally:
        if srv.thread.is_alive():
            srv.join()


def test_idle_timeout_ends_the_run_after_ticking_started():
    cfg = virtual_cfg()
    srv = ServerThread(SCENARIO, cfg, idle_timeout_s=0.2)
    try:
        with open_node_bus(cfg, tx_ids=FW_TX) as bus:
            fw = FakeFw(bus)
            fw.wait_devices()
            time.sleep(0.3)  # before ticking: no idle timeout
            assert srv.thread.is_alive()
            for k in range(3):
                fw.sync(k)
                fw.command(k, 0.0, 0.0)
            t0 = time.monotonic()
            srv.thread.join(30.0)
            # not before its timeout; how much after it is the machine's load (not asserted)
            assert not srv.thread.is_alive() and 0.15 < time.monotonic() - t0
            stats = srv.join()
            assert stats.exit_reason == "idle-timeout" and stats.ticks == 3
            while fw.recv(0.05) is not None:
                pass
            assert {a for a, s in fw.heartbeats if s == 4} == SIM_HEARTBEATS
            assert {a for a, s in fw.heartbeats if s == 5} == SIM_HEARTBEATS  # operational while ticking
    finally:
        if srv.thread.is_alive():
            srv.join()


# sim time against the wall clock within 30 ms: make test-all (tests/test_sim_realtime.py drives real
# time on a clock the test sets)
@pytest.mark.full
def test_realtime_physics_follows_the_wall_clock():
    cfg = virtual_cfg()
    srv = ServerThread(SCENARIO, cfg, realtime=True)
    try:
        with open_node_bus(cfg, tx_ids=FW_TX) as bus:
            fw = FakeFw(bus)
            fw.wait_devices()
            t0 = time.perf_counter()
            sim = []
            for k in range(40):
                ans = fw.sync(k)
                sim.append((time.perf_counter() - t0, C["TruthTorque"].decode(one(ans, "TruthTorque"))[2] * 1e-6))
                assert C["ImuMotion"].decode(one(ans, "ImuMotion"))[6] == k
                fw.command(k, *control(ans))
                time.sleep(0.004)
            fw.stop()
            stats = srv.join()
        assert stats.exit_reason == "fw-stopped" and stats.ticks == 40
        assert all(b >= a for (_, a), (_, b) in zip(sim, sim[1:]))
        wall, t_sim = sim[-1]
        assert t_sim == pytest.approx(wall, abs=0.03)
    finally:
        if srv.thread.is_alive():
            srv.join()


# --------------------------------------------------------------------------------------------------
# units


def test_wrap_int24():
    assert wrap_int24(0) == 0 and wrap_int24(-1) == -1
    assert wrap_int24(8388607) == 8388607 and wrap_int24(8388608) == -8388608
    assert wrap_int24(-8388609) == 8388607 and wrap_int24(3 * 16777216 + 5) == 5


def test_motor_driver_watchdog_and_e2e_with_injected_clock():
    codecs = make_codecs()
    drv = MotorDriverNode("L", codecs, watchdog_s=0.1)
    tx = E2EProtector(C["MotorCmd_L"])

    def frame(torque, mode=1):
        buf = bytearray(8)  # raw: the codec would clamp an out-of-range mode into [0|1]
        C["MotorCmd_L"].encode_raw_into(buf, 0, 0, mode, round(torque * 1000), 0)
        tx.protect(buf)
        return buf

    assert not drv.poll(100.0) and drv.state == 0  # not armed before the first command
    assert drv.on_cmd(frame(1.5), 10.0) and drv.torque_nm == 1.5 and drv.state == 1
    assert not drv.poll(10.099)
    bad = frame(7.0)
    bad[3] ^= 0x01
    assert not drv.on_cmd(bad, 10.05) and drv.torque_nm == 1.5 and drv.bad_frames == 1
    assert drv.poll(10.1001) and drv.torque_nm == 0.0 and drv.state == 2 and drv.faults & FAULT_WATCHDOG
    good = frame(2.0)
    assert drv.on_cmd(good, 10.2) and drv.torque_nm == 2.0 and drv.state == 1 and drv.faults == 0
    assert not drv.on_cmd(good, 10.21) and drv.repeated == 1  # same alive again: not new data
    assert drv.on_cmd(frame(3.0, mode=0), 10.22) and drv.torque_nm == 0.0 and drv.state == 0
    assert not drv.on_cmd(frame(3.0, mode=5), 10.23) and drv.bad_frames == 2
    assert not drv.on_cmd(b"\x00" * 7, 10.24) and drv.bad_frames == 3


def test_truth_dist_formula_matches_dynamics_terms():
    plant = Plant(PlantParams(), Terrain.from_segments(((0.0, 8.0),)))
    plant.reset(v_mps=0.7, theta_rad=0.1, psi_rad=0.4, theta_rate_rps=-0.3, yaw_rate_rps=0.5)
    plant.set_payload(payload_of(PayloadEvent(0.0, 3.0, forward_m=0.1, lateral_m=0.1)))
    plant.command_torque(2.0, -1.0)
    plant.advance(0.01)
    assert TruthNode(plant.params, make_codecs()).disturbance(plant) == pytest.approx(
        true_disturbance(plant), rel=1e-9, abs=1e-9
    )


# --------------------------------------------------------------------------------------------------
# the CLI


def test_cli_help_documents_units(capsys):
    with pytest.raises(SystemExit) as exc:
        sim_main.main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for text in ("[deg]", "[m/s]", "[kg]", "[Hz]", "[ms", "--realtime", "--port", "ramp-climb"):
        assert text in out


def test_cli_unknown_scenario_exits_2_with_the_list(capsys):
    assert sim_main.main(["no-such-scenario"]) == 2
    err = capsys.readouterr().err
    assert "no-such-scenario" in err and "ramp-climb" in err and len(err.strip().splitlines()) == 1


def test_cli_bus_open_error_exits_2_with_one_line(capsys):
    assert sim_main.main(["ramp-climb", "--interface", "socketcan", "--channel", "twipnone0"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cannot open CAN bus" in err


def _child_env(tmp_path) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["HOME"] = str(tmp_path)  # no user can.conf
    env["PYTHONPATH"] = str(REPO)
    return env


def _udp_args(cfg: BusConfig) -> list[str]:
    return ["--interface", "udp_multicast", "--channel", str(cfg.channel), "--port", str(cfg.kwargs["port"])]


def _stop_child(proc: subprocess.Popen) -> tuple[str, str]:
    if proc.poll() is None:
        proc.kill()
    out, err = proc.communicate(timeout=10)
    return out, err


@pytest.mark.bus
def test_subprocess_twip_sim_over_udp_multicast(tmp_path):
    n = 50
    cfg = unique_udp_channel()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sim_bus.main",
            "ramp-climb",
            "--seed",
            "3",
            *_udp_args(cfg),
            "--idle-timeout",
            "5",
            "--max-wall",
            "30",
        ],
        cwd=REPO,
        env=_child_env(tmp_path),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        with open_node_bus(cfg, tx_ids=FW_TX) as bus:
            fw = FakeFw(bus)
            fw.wait_devices(timeout=20.0)
            t0 = time.perf_counter()
            for k in range(n):
                ans = fw.sync(k, timeout=1.0, retries=2)
                assert C["MotorFb_R"].decode(one(ans, "MotorFb_R"))[5] == k
                assert C["TruthVel"].decode(one(ans, "TruthVel"))[3] == k
                fw.command(k, *control(ans))
            rate = n / (time.perf_counter() - t0)
            fw.stop()
            assert proc.wait(10) == 0
            end = time.monotonic() + 1.0
            while {a for a, s in fw.heartbeats if s == 4} != SIM_HEARTBEATS and time.monotonic() < end:
                fw.recv(0.05)
            assert {a for a, s in fw.heartbeats if s == 4} == SIM_HEARTBEATS
        _, err = _stop_child(proc)
        summary = err.strip().splitlines()[-1]
        assert "fw-stopped" in summary and f"ticks={n}" in summary, err
        print(f"\nlockstep over udp_multicast: {rate:.0f} ticks/s (fake FW round trip); {summary}")
    finally:
        _stop_child(proc)


@pytest.mark.bus
def test_subprocess_sigterm_is_a_clean_exit(tmp_path):
    cfg = unique_udp_channel()
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim_bus.main", "payload-lateral", *_udp_args(cfg), "--max-wall", "30"],
        cwd=REPO,
        env=_child_env(tmp_path),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        with open_node_bus(cfg, tx_ids=FW_TX) as bus:
            fw = FakeFw(bus)
            fw.wait_devices(timeout=20.0)
            for k in range(5):
                fw.command(k, *control(fw.sync(k, timeout=1.0, retries=2)))
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(10) == 0
            end = time.monotonic() + 1.0
            while {a for a, s in fw.heartbeats if s == 4} != SIM_HEARTBEATS and time.monotonic() < end:
                fw.recv(0.05)
            assert {a for a, s in fw.heartbeats if s == 4} == SIM_HEARTBEATS
        _, err = _stop_child(proc)
        assert "SIGTERM" in err.strip().splitlines()[-1] and "ticks=5" in err, err
    finally:
        _stop_child(proc)
