"""``twip bringup``: the checks before the first balance, the robot on a stand (docs/bringup.md).

The robot file (``hal.robotfile``) says which drives and which IMU the robot has and how they are
mounted; these checks compare that with what the robot does, and name the key to change:

1. **Devices**: the heartbeats of both drives and the IMU (a serial IMU: its samples), as
   ``twip-fw`` waits for them. Before anything is sent the bus is listened to for
   :data:`LISTEN_S`: a ``Heartbeat_FW`` or a ``Sync`` means a firmware (or another bring-up) is
   the bus master already, and nothing is done (exit 2).
2. **Spin** (each wheel in turn): the drive is armed, a small forward wheel torque T is commanded
   for ``spin_s`` (default 0.5 N m or 10 % of the drive's ``torque_limit_nm``, whichever is
   smaller, for 0.4 s), then zero torque for :data:`COAST_S` while the wheel coasts, then the drive
   is disarmed. From the drive's reported position (wheel side: after the file's direction and
   gear, as the firmware reads it) the turn and the mean accelerations of both phases come from
   least-squares parabolas.

   *Sign*: forward torque must turn the wheel forward (the position must increase). A robot
   file's ``direction`` is applied to the torque and to the position alike (hal.odrive,
   hal.cubemars), so a wrong ``direction`` cancels here; what this catches is a drive whose own
   motor and encoder directions disagree (its configuration, not the file's). The file's
   direction is checked against a turn by hand (step 4).

   *Scale*: the measured acceleration is compared with ``T / J``, J the wheel's spin inertia
   ``robot.j_wheel_kgm2`` (the motor's rotor inertia reflected through the gear, ``g^2 J_rotor``,
   is taken as about 0). With a wrong gear ratio in the file (``g_file``, the drive's true one
   ``g_true``) the motor gets ``T / g_file``, the wheel ``T g_true / g_file``, and the reported
   angle is the motor's divided by ``g_file``: the measured acceleration is off by
   ``(g_true / g_file)^2``, so ``g_true ~ g_file sqrt(ratio)``. Friction lowers the acceleration
   under torque and decelerates the coasting wheel by about the same torque (the same factor
   ``g_true / g_file`` applies to it): ``a_spin - a_coast`` is the friction-free ``T / J`` to
   first order (the viscous part is a little larger while coasting, at the higher speed: the
   estimate comes out a few percent high). The ratio ``(a_spin - a_coast) / (T / J)`` must be in
   :data:`RATIO_BAND` (0.5 .. 2: a gear ratio within a factor 1.4, an inertia within 2x). When
   the wheel stopped within the coast window (much friction, e.g. a gearbox) only the raw
   ``a_spin / (T / J)`` is left, and friction may take a good part of T: it must be in
   :data:`RATIO_BAND_RAW` (0.25 .. 2: the simulated axle friction, 0.05 N m Coulomb and
   0.01 N m s/rad, gives 0.8 at 0.5 N m; a gearbox's friction may take half the torque). A
   wheel that turns less than :data:`MIN_TURN_RAD` did not move at all (blocked, on the ground,
   a drive that applies nothing, or a gear ratio in the file far too high).

   *Model* (cubemars-mit): the reply's velocity against the rate of its position (slope against
   slope, :func:`velocity_ratio`) must be in :data:`VELOCITY_BAND`. A file naming another AK model
   than the motor's decodes the replies with the wrong ranges: an AK60-6 file (V +-45, T +-15) on
   AK80-9s (V +-50, T +-18; P +-12.5 both) reads the velocity at 0.90 of the position's rate while
   the motor applies 1.2x each torque, inside the scale band above. :func:`model_check` names
   ``drives.model`` and the model whose ranges fit the velocity ratio and the torque scale measured.
3. **IMU**: the operator tilts the robot forward by 10-20 deg and holds it (a prompt on a
   terminal; ``--yes`` or a stdin that is no terminal: no prompt); for up to
   :data:`TILT_WATCH_S` the IMU's pitch must rise by more than :data:`TILT_RAD`. Falling by as much:
   the pitch sign is wrong; hardly moving while the roll moves: the axis is wrong. For a serial IMU
   the sensor's own angles show which sensor axis turned and which way, and from that the
   ``imu.mount`` that reads it as pitch (``hal.serial_imu.parse_mounting``).
4. **Direction** (each wheel in turn): the operator turns the wheel forward (the top of the tyre
   toward the front) about a quarter turn by hand, the drives disarmed; the drive's position must
   rise by more than :data:`TURN_RAD`. Falling: ``drives.<side>.direction`` is wrong; the other
   drive reporting the turn: the node IDs are swapped.

Exit: 0 every check passed, 1 one failed (each failure names the robot-file key and its new value
where there is one), 2 a bad file, bad options, or another bus master. On every way out (the end,
an exception, Ctrl-C) the drives get zero torque and are disarmed (``FirmwareLoop.shutdown_commands``).

The loop is ``twip-fw``'s without its controller and supervisor: ``firmware_py.loop.FirmwareLoop``
is built with the file's drives (``hal.drives.make_drives``) and IMU and used for what it does on
the bus (routing frames to the drives' ``take``, the device wait, collecting a tick's feedback,
lockstep with the simulator, the shutdown frames); each tick here sends ``Sync`` (the bus master:
the twip drives and IMU answer it; in lockstep the simulator advances one tick per Sync), collects,
and sends each drive's ``command`` with this module's torque, on and arm flags. The firmware's
``step`` is not used: its supervisor would see a spinning wheel without a yaw rate as an encoder
fault, and it commands torque only while BALANCING.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

from firmware_py.loop import NMT_OPERATIONAL
from firmware_py.supervision import FB_IMU, FB_L, FB_R
from hal.drives import get_profile

__all__ = [
    "Check",
    "Bringup",
    "BringupAbort",
    "spin_check",
    "model_check",
    "velocity_ratio",
    "tilt_check",
    "turn_check",
    "suggest_mount",
    "other_master",
    "fit_parabola",
    "exit_code",
]

DEFAULT_TORQUE_NM = 0.5  # wheel side
TORQUE_FRACTION = 0.1  # ... or this fraction of the drive's torque_limit_nm, whichever is smaller
DEFAULT_SPIN_S = 0.4
COAST_S = 0.2  # zero torque, the wheel coasting, before the drive is disarmed
SETTLE_S = 0.05  # armed at zero torque before the torque
ARM_TIMEOUT_S = 2.0
DISARM_S = 0.3
LISTEN_S = 0.35  # three 10 Hz heartbeats of a running firmware
MIN_TURN_RAD = 0.05
RATIO_BAND = (0.5, 2.0)
RATIO_BAND_RAW = (0.25, 2.0)
#: the reply's velocity over the rate of its position (cubemars-mit: the model's V and P ranges);
#: the AK models' ranges differ by 10 % or more where they differ (45 against 50 rad/s)
VELOCITY_BAND = (0.95, 1.05)
MIN_SAMPLES = 5
TILT_RAD = 0.1
TILT_WATCH_S = 8.0
AXIS_RAD = 0.05  # "barely moves": the pitch within this while the roll moved by TILT_RAD
TURN_RAD = 0.5
TURN_WATCH_S = 8.0
STILL_RPS = 0.3  # a wheel slower than this is still (before a turn by hand)
STILL_WAIT_S = 3.0
SETTLE_WAIT_S = 2.0  # after a decision: until the tilt is held / the hand has let go, at most this long
HELD_RPS = 0.05  # a tilt is held when the pitch rate is below this
LOST_S = 0.5  # no fresh feedback from a device for this long (tick time): the bring-up stops
LOST_HB_S = 1.0  # ... or no heartbeat (wall time; a serial IMU: no sample)
FEEDBACK_DEADLINE = 0.75  # real time: feedback awaited until this fraction of the period

SIDES = ("right", "left")


class BringupAbort(RuntimeError):
    """The bring-up cannot go on (a device lost): reported as a failed check."""


@dataclass
class Check:
    """One check's result. ``key``/``value``/``now``: the robot-file key to change, its new and its
    present value (None where no key of the file is the cause)."""

    step: str
    ok: bool
    message: str
    key: str | None = None
    value: Any = None
    now: Any = None
    data: dict = field(default_factory=dict)

    def line(self) -> str:
        if self.ok:
            return f"ok    {self.step}: {self.message}"
        if self.key is None:
            return f"FAIL  {self.step}: {self.message}"
        fix = f": set {self.key} = {_show(self.value)} (now {_show(self.now)})" if self.value is not None else ""
        return f"FAIL  {self.step}: {self.key}: {self.message}{fix}"


def _show(v: Any) -> str:
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, float):
        return f"{v:g}"
    return "none" if v is None else str(v)


def exit_code(checks) -> int:
    return 0 if checks and all(c.ok for c in checks) else 1


# --------------------------------------------------------------------------------------------------
# analysis (pure functions of the recorded samples)


def fit_parabola(ts, ps) -> tuple[float, float, float]:
    """Least-squares ``p(t) = p0 + v0 tau + a tau^2 / 2`` (tau from the first sample): (a, v0, v_end)."""
    import numpy as np

    t = np.asarray(ts, dtype=float)
    tau = t - t[0]
    c2, c1, _c0 = np.polyfit(tau, np.asarray(ps, dtype=float), 2)
    return float(2.0 * c2), float(c1), float(c1 + 2.0 * c2 * tau[-1])


def velocity_ratio(ts, ps, vs) -> float | None:
    """The drive's reported velocity over the rate of its reported position: the slope of a line
    through (t, v) over the acceleration of a parabola through (t, p). Slopes, not values: a
    velocity filtered with a lag (a constant offset under a constant acceleration) reads 1 too.
    None without enough samples or acceleration."""
    import numpy as np

    if len(ts) < MIN_SAMPLES or len(vs) != len(ts):
        return None
    a_pos, _v0, _v1 = fit_parabola(ts, ps)
    t = np.asarray(ts, dtype=float)
    a_vel = float(np.polyfit(t - t[0], np.asarray(vs, dtype=float), 1)[0])
    if not abs(a_pos) > 1e-6:
        return None
    return a_vel / a_pos


def model_check(name: str, side: str, config, ratio: float, accel_ratio: float | None, data: dict) -> Check | None:
    """cubemars-mit: the reply's velocity against its position's rate (``ratio``) is the model's
    check. A file naming model F on a motor M decodes M's replies with F's ranges: the velocity reads
    (F.v_max / M.v_max) / (F.p_max / M.p_max) of the position's rate, and the motor applies
    M.t_max / F.t_max of each torque while the reply's torque echoes the command (docs/bringup.md).
    None when the ratio fits; else a failed check naming the models that fit both the ratio and the
    torque scale measured (``accel_ratio``: the spin's friction-corrected a / (T/J))."""
    from hal.cubemars import MODELS, get_model

    lo, hi = VELOCITY_BAND
    if lo <= ratio <= hi:
        return None
    f = get_model(config.model)

    def v_ratio(m):
        return (f.v_max / m.v_max) * (m.p_max / f.p_max)

    def t_ratio(m):  # the torque applied over the command, as the file's positions read it
        return (m.t_max / f.t_max) * (f.p_max / m.p_max)

    fits = [m for m in MODELS.values() if m is not f and abs(v_ratio(m) / ratio - 1.0) < hi - 1.0]
    if accel_ratio is not None and accel_ratio > 0.0:
        fits.sort(key=lambda m: abs(math.log(t_ratio(m) / accel_ratio)))
    msg = (
        f"drive {side[0].upper()}: the reply's velocity is {ratio:.2f} of the position's rate: the motor's V range "
        f"is not {f.name}'s +-{f.v_max:g} rad/s"
    )
    if fits:
        m = fits[0]
        msg += f" ({m.name}'s +-{m.v_max:g} would give 1.00"
        if accel_ratio is not None:
            msg += (
                f"; its torque range +-{m.t_max:g} N m applies {t_ratio(m):.2f} of the command, measured "
                f"{accel_ratio:.2f}"
            )
        msg += ")"
    data["velocity_ratio"] = round(ratio, 3)
    return Check(
        name,
        False,
        msg,
        key="drives.model",
        value=fits[0].name if fits else None,
        now=config.model,
        data=data,
    )


def spin_check(
    side: str,
    config,
    torque_nm: float,
    j_kgm2: float,
    spin: tuple,
    coast: tuple,
    velocities=None,
) -> Check:
    """The sign and scale of one wheel's spin (module docstring, step 2). ``spin``/``coast``:
    (times [s], wheel positions [rad]) under the torque (from its first tick to the first tick
    without) and coasting after it. ``velocities``: (times, positions, the drive's reported
    velocities) under the torque, for the model check of cubemars-mit drives (:func:`model_check`)."""
    name = f"spin {side}"
    where = f"drives.{side}"
    ts, ps = spin
    if len(ts) < MIN_SAMPLES:
        return Check(name, False, f"only {len(ts)} position samples under torque (feedback missing)")
    delta = ps[-1] - ps[0]
    a_spin, _v0, v_end = fit_parabola(ts, ps)
    expect = torque_nm / j_kgm2
    data = {"torque_nm": torque_nm, "delta_rad": round(delta, 4), "accel_rps2": round(a_spin, 3)}
    data["expected_rps2"] = round(expect, 3)
    if abs(delta) < MIN_TURN_RAD:
        return Check(
            name,
            False,
            f"the wheel did not turn ({delta:+.3f} rad in {ts[-1] - ts[0]:.2f} s at {torque_nm:g} N m): blocked, "
            f"touching the ground, a drive that applies no torque, or {where}.gear ({config.gear_ratio:g}) far too "
            "high",
            data=data,
        )
    if delta < 0.0:
        return Check(
            name,
            False,
            f"the wheel turned backward ({delta:+.3f} rad) for a forward torque: the drive's motor and encoder "
            f"directions disagree; that is the drive's own configuration, not the robot file's ({where}.direction "
            "turns torque and position alike)",
            data=data,
        )
    a_coast = None
    if len(coast[0]) >= MIN_SAMPLES:
        a_c, v_c0, v_c1 = fit_parabola(*coast)
        if v_c0 > 0.0 and v_c1 > 0.0 and a_c < 0.0:  # still turning forward at the end: friction measured
            a_coast = a_c
            data["coast_rps2"] = round(a_c, 3)
    raw = a_spin / expect
    data["ratio_raw"] = round(raw, 3)
    if a_coast is not None:
        ratio, (lo, hi), what = (a_spin - a_coast) / expect, RATIO_BAND, "friction-corrected"
    else:
        ratio, (lo, hi), what = raw, RATIO_BAND_RAW, "raw (the wheel stopped while coasting)"
    data["ratio"] = round(ratio, 3)
    data["speed_rps"] = round(v_end, 2)
    note = ""
    if velocities is not None:
        vr = velocity_ratio(*velocities)
        if vr is not None:
            data["velocity_ratio"] = round(vr, 3)
            if getattr(config, "model", None) is not None:
                bad = model_check(name, side, config, vr, ratio if a_coast is not None else raw, data)
                if bad is not None:
                    return bad
                note = f"; the reply's velocity {vr:.2f} of the position's rate ({config.model}'s ranges)"
    meas = (
        f"turned {delta:+.2f} rad, {a_spin:.1f} rad/s^2 under {torque_nm:g} N m"
        + (f", {a_coast:.1f} rad/s^2 coasting" if a_coast is not None else "")
        + f": {ratio:.2f} of T/J = {expect:.1f} rad/s^2 ({what})"
        + note
    )
    if lo <= ratio <= hi:
        return Check(name, True, meas, data=data)
    if "gear" in get_profile(config.profile).fixed:
        # a drive without a gear setting (twip's): the inertia in the file (or the drive's torque) is off
        j_new = round(j_kgm2 / ratio, 4)
        return Check(
            name,
            False,
            f"{meas}, outside {lo:g}..{hi:g}: the drive's torque is not what it is told, or the wheel's inertia "
            "is not the file's",
            key="robot.j_wheel_kgm2",
            value=j_new,
            now=j_kgm2,
            data=data,
        )
    g_new = round(config.gear_ratio * math.sqrt(ratio), 2)
    return Check(
        name,
        False,
        f"{meas}, outside {lo:g}..{hi:g}: a wrong gear ratio is off by (g_true/g_file)^2, here g_true ~ "
        f"{config.gear_ratio:g} x sqrt({ratio:.2f}) (or robot.j_wheel_kgm2 is wrong)",
        key=f"{where}.gear",
        value=g_new,
        now=config.gear_ratio,
        data=data,
    )


def suggest_mount(d_sensor_x: float, d_sensor_y: float) -> str | None:
    """The ``imu.mount`` that reads a forward tilt as rising pitch, from how much the sensor's own
    angles about its x and y axes moved (sensor z up). None if no valid mounting fits."""
    from hal.serial_imu import parse_mounting

    axis, other, d = ("x", "y", d_sensor_x) if abs(d_sensor_x) >= abs(d_sensor_y) else ("y", "x", d_sensor_y)
    pitch = f"{axis}{'+' if d > 0 else '-'}"
    for roll in (f"{other}+", f"{other}-"):
        try:
            parse_mounting(f"{roll},{pitch}")
        except ValueError:
            continue
        return f"{roll},{pitch}"
    return None


def tilt_check(imu_profile: str, mount: str | None, d_pitch: float, d_roll: float | None, d_raw, watched_s: float):
    """The IMU check from the largest changes seen (module docstring, step 3). ``d_raw``: the
    serial sensor's own (x, y) angle changes, None for the CAN IMU."""
    data = {"d_pitch_rad": round(d_pitch, 4), "watched_s": round(watched_s, 2)}
    if d_roll is not None:
        data["d_roll_rad"] = round(d_roll, 4)
    from hal.imus import is_serial

    serial = is_serial(imu_profile)
    now = mount or "x+,y+"
    right = suggest_mount(*d_raw) if serial and d_raw is not None else None
    if d_raw is not None:
        data["d_sensor_x_rad"], data["d_sensor_y_rad"] = round(d_raw[0], 4), round(d_raw[1], 4)
    if d_pitch > TILT_RAD:
        return Check("imu", True, f"pitch rose {d_pitch:+.3f} rad for the forward tilt", data=data)
    if d_pitch < -TILT_RAD:
        msg = f"the pitch fell ({d_pitch:+.3f} rad) for a forward tilt: its sign is wrong"
        if not serial:
            return Check("imu", False, msg + " (the twip IMU has no mounting in the robot file: its own setting)")
        return Check("imu", False, msg, key="imu.mount", value=right, now=now, data=data)
    if d_roll is not None and abs(d_roll) > TILT_RAD and abs(d_pitch) < AXIS_RAD:
        which = "x" if abs(d_raw[0]) >= abs(d_raw[1]) else "y"
        msg = (
            f"the pitch barely moved ({d_pitch:+.3f} rad) but the roll did ({d_roll:+.3f} rad): the axis is wrong "
            f"(the sensor turned about its {which} axis)"
        )
        return Check("imu", False, msg, key="imu.mount", value=right, now=now, data=data)
    return Check(
        "imu",
        False,
        f"no forward tilt seen in {watched_s:.0f} s (pitch {d_pitch:+.3f} rad"
        + (f", roll {d_roll:+.3f} rad" if d_roll is not None else "")
        + "): was the robot tilted? A frozen IMU looks the same",
        data=data,
    )


def turn_check(side: str, configs, d_self: float, d_other: float, watched_s: float) -> Check:
    """The direction check of one wheel turned forward by hand (module docstring, step 4)."""
    name = f"turn {side}"
    i = SIDES.index(side)
    c, o = configs[i], configs[1 - i]
    other = SIDES[1 - i]
    data = {"delta_rad": round(d_self, 4), "other_rad": round(d_other, 4), "watched_s": round(watched_s, 2)}
    if d_self > TURN_RAD:
        return Check(name, True, f"a forward turn by hand read {d_self:+.2f} rad", data=data)
    if d_self < -TURN_RAD:
        msg = f"a forward turn by hand read as backward ({d_self:+.2f} rad)"
        prof = get_profile(c.profile)
        if "direction" in prof.fixed:
            return Check(name, False, msg + f": {prof.fixed_why} (its own setting)", data=data)
        return Check(name, False, msg, key=f"drives.{side}.direction", value=-c.direction, now=c.direction, data=data)
    if abs(d_other) > TURN_RAD:
        msg = f"the {other} drive reported the turn of the {side} wheel ({d_other:+.2f} rad): the drives are swapped"
        if c.node_id is None:
            return Check(name, False, msg + " (twip drives: their own side setting)", data=data)
        return Check(
            name,
            False,
            msg + f" (and drives.{other}.node_id = {c.node_id})",
            key=f"drives.{side}.node_id",
            value=o.node_id,
            now=c.node_id,
            data=data,
        )
    return Check(
        name, False, f"no turn seen in {watched_s:.0f} s ({d_self:+.3f} rad): was the wheel turned?", data=data
    )


def other_master(bus, codecs, listen_s: float = LISTEN_S) -> str | None:
    """Listen ``listen_s`` before sending anything: the name of a bus master's frame heard
    (``Heartbeat_FW`` or ``Sync``), else None."""
    ids = {codecs[n].frame_id: n for n in ("Heartbeat_FW", "Sync")}
    t_end = time.perf_counter() + listen_s
    while True:
        left = t_end - time.perf_counter()
        if left <= 0.0:
            return None
        msg = bus.recv(left)
        if msg is not None and not msg.is_extended_id and msg.arbitration_id in ids:
            return ids[msg.arbitration_id]


# --------------------------------------------------------------------------------------------------
# the loop


class Bringup:
    """The bring-up of one robot file's robot on ``bus`` (module docstring).

    ``rf``: a loaded ``hal.robotfile.RobotFile``; ``imu_port`` beats the file's serial port;
    ``torque_nm`` None: the default per drive; ``ask``: None (no prompts) or a function that shows
    a prompt and returns when the operator is ready (called on a thread while the loop ticks);
    ``say``: where the progress lines go.
    """

    def __init__(
        self,
        rf,
        bus,
        *,
        imu_port: str | None = None,
        torque_nm: float | None = None,
        spin_s: float = DEFAULT_SPIN_S,
        realtime: bool = False,
        ask: Callable[[str], Any] | None = None,
        say: Callable[[str], Any] = print,
        device_timeout_s: float = 10.0,
        lockstep_timeout_s: float = 1.0,
        identify: str | None = None,
    ) -> None:
        from firmware_py.controller import Controller
        from firmware_py.loop import FirmwareLoop
        from firmware_py.params import ControllerParams, RobotParams, SafetyParams
        from hal.codec import CodecSet
        from hal.drives import make_drives
        from hal.robotfile import build

        self.rf = rf
        self.bus = bus
        self.say = say
        self.ask = ask
        self.spin_s = float(spin_s)
        self.realtime = bool(realtime)
        self.device_timeout_s = float(device_timeout_s)
        self.identify = identify  # the log the identification spins go to (None: not run)
        self.robot = build(rf, "robot", RobotParams, rf.robot)
        rate = rf.rate_hz
        params = build(rf, "controller", ControllerParams, {"rate_hz": rate})
        self.torques = []
        for side, c in zip(SIDES, rf.drives):
            t = min(DEFAULT_TORQUE_NM, TORQUE_FRACTION * c.torque_limit_nm) if torque_nm is None else float(torque_nm)
            if not (t > 0.0 and t <= c.torque_limit_nm):
                raise rf.error(
                    f"drives.{side}.torque_limit_nm",
                    f"--torque {t:g} N m must be > 0 and within the drive's limit {c.torque_limit_nm:g} N m",
                )
            self.torques.append(t)
        self.codecs = codecs = CodecSet.from_dbc()
        sp = SafetyParams()
        self.serial = None
        if rf.imu.serial:
            from hal.serial_imu import SerialImu, parse_mounting

            port = imu_port or rf.imu.port
            if not port:
                raise rf.error("imu.port", "the serial IMU's port is not in the file: set it or give --imu-port PATH")
            mounting = parse_mounting(rf.imu.mount) if rf.imu.mount else None
            try:
                self.serial = SerialImu(
                    rf.imu.profile,
                    port,
                    rf.imu.baud,
                    mounting,
                    max_pitch_rad=sp.max_pitch_rad,
                    max_rate_rps=sp.max_rate_rps,
                )
            except (OSError, ValueError) as exc:
                raise rf.error("imu.port", f"{port}: {exc}") from None
        try:
            drives = make_drives(rf.drives, codecs, max_wheel_rate_rps=sp.max_wheel_rate_rps, rate_hz=rate)
            self.loop = FirmwareLoop(
                bus,
                Controller(params, self.robot),
                codecs,
                rate_hz=rate,
                realtime=self.realtime,
                lockstep_timeout_s=lockstep_timeout_s,
                drives=drives,
                serial_imu=self.serial,
                imu_rate_hz=rf.imu_rate_hz or 100.0,
                safety=sp,
            )
        except BaseException:
            self.close()
            raise
        self.drives = (self.loop.drv_r, self.loop.drv_l)
        self.period = self.loop.period
        self.k = 0
        self.t = 0.0  # the tick's time from the first Sync [s]
        self.t0 = self.t_first = 0.0
        self.fresh_t = [0.0, 0.0, 0.0]  # last fresh feedback: right, left, IMU [s]
        self.checks: list[Check] = []

    # -- one tick -------------------------------------------------------------------------------
    def tick(self, side: int = -1, torque: float = 0.0, on: bool = False, arm: bool = False) -> int:
        """One tick: Sync, the tick's feedback, the two commands (``side``: the drive that gets
        ``torque``/``on``/``arm``; the other one zero and disarmed). Returns the Feedback bits."""
        loop, bus, k = self.loop, self.bus, self.k
        now = time.perf_counter()
        if self.realtime:
            if k == 0:
                self.t0 = self.t_first = now
            sched = self.t0 + k * self.period
            if sched > now:
                time.sleep(sched - now)
            elif now - sched > self.period:  # late: re-anchor rather than burst (the time still counts)
                skip = int((now - sched) / self.period)
                self.t0 += skip * self.period
                sched += skip * self.period
            deadline = sched + FEEDBACK_DEADLINE * self.period
            self.t = sched - self.t_first
        else:
            deadline = now + loop.lockstep_timeout_s
            self.t = k * self.period
        loop.tick = k
        loop.k16 = k & 0xFFFF
        bus.send(loop.sync.encode(k & 0xFFFFFFFF, loop.period_us))
        now = time.perf_counter()
        if now >= loop.next_hb:
            loop._heartbeat(NMT_OPERATIONAL, now)
        got = loop.collect(k & 0xFF, deadline)
        for i, (bit, d) in enumerate(((FB_R, self.drives[0]), (FB_L, self.drives[1]))):
            if got & bit:
                self.fresh_t[i] = self.t
            else:
                d.missed_tick()
        if got & FB_IMU:
            self.fresh_t[2] = self.t
        for j, d in enumerate(self.drives):
            bus.send(d.command(torque, k, on, arm) if j == side else d.command(0.0, k, False, False))
        self.k = k + 1
        names = ("the right drive", "the left drive", "the IMU")
        for name, t in zip(names, self.fresh_t):
            if self.t - t > LOST_S:
                raise BringupAbort(f"no fresh feedback from {name} for {self.t - t:.2f} s")
        wall = time.perf_counter()
        for name, dev in zip(names, ("DRV_R", "DRV_L", "IMU")):
            if wall - loop.hb_seen[dev] > LOST_HB_S:
                raise BringupAbort(f"{name} fell silent: no heartbeat for {wall - loop.hb_seen[dev]:.2f} s")
        return got

    def ticks_for(self, seconds: float) -> int:
        return max(1, int(round(seconds / self.period)))

    def wait_operator(self, text: str) -> None:
        """Show ``text``; with a prompt, tick (drives disarmed) until the operator is ready."""
        if self.ask is None:
            self.say(f"  operator: {text} (not waiting for Enter: --yes or no terminal)")
            return
        done = threading.Event()

        def run():
            try:
                self.ask(f"  operator: {text}; press Enter, then do it: ")
            except (EOFError, OSError):
                pass
            done.set()

        threading.Thread(target=run, daemon=True).start()
        while not done.is_set():
            self.tick()

    # -- the steps ------------------------------------------------------------------------------
    def run(self) -> list[Check]:
        """Every check in order; zero torque and disarmed drives on every way out."""
        rf = self.rf
        self.say(f"bringup: {rf.path}: drives {rf.drives[0].profile}, IMU {rf.imu.profile}, {rf.rate_hz:g} Hz")
        try:
            if not self.loop.wait_devices(self.device_timeout_s):
                missing = [n for n in ("DRV_R", "DRV_L", "IMU") if not self.loop.hb_seen[n]]
                self.checks.append(
                    Check(
                        "devices",
                        False,
                        f"no heartbeat from {', '.join(missing)} within {self.device_timeout_s:g} s on "
                        f"{self.bus.channel_info} (the bus, the drives' node_id, the IMU's port)",
                    )
                )
                self.say(self.checks[-1].line())
                return self.checks
            self.checks.append(Check("devices", True, "heartbeats of both drives and the IMU"))
            self.say(self.checks[-1].line())
            for i in (0, 1):
                self._step(self.spin, i)
            self._step(self.tilt)
            for i in (0, 1):
                self._step(self.turn, i)
            if self.identify is not None:
                self._step(self.identify_spins)
        except BringupAbort as exc:
            self.checks.append(Check("abort", False, str(exc)))
            self.say(self.checks[-1].line())
        finally:
            self.loop.shutdown_commands(self.k)  # zero torque, disarm, Heartbeat_FW stopped
        return self.checks

    def _step(self, fn, *args) -> None:
        c = fn(*args)
        self.checks.append(c)
        self.say(c.line())

    def spin(self, i: int) -> Check:
        side = SIDES[i]
        d, cfg, T = self.drives[i], self.rf.drives[i], self.torques[i]
        self.say(f"  spin {side}: {T:g} N m forward for {self.spin_s:g} s (watch: the {side} wheel turns forward)")
        t_end = self.t + ARM_TIMEOUT_S
        while not d.armed:
            self.tick(i, 0.0, False, True)
            if self.t > t_end:
                return Check(
                    f"spin {side}", False, f"the drive did not arm within {ARM_TIMEOUT_S:g} s (state {d.state})"
                )
        for _ in range(self.ticks_for(SETTLE_S)):
            self.tick(i, 0.0, True, True)
        rec = []  # (phase, t, position) of the fresh samples
        for phase, torque, n in (("spin", T, self.ticks_for(self.spin_s)), ("coast", 0.0, self.ticks_for(COAST_S))):
            for _ in range(n):
                got = self.tick(i, torque, True, True)
                if self._fresh(got, i):
                    rec.append((phase, self.t, d.position_rad, d.velocity_rps))
        # the first tick of the next phase sees the end of the previous one
        got = self.tick(i, 0.0, False, False)
        if self._fresh(got, i):
            rec.append(("end", self.t, d.position_rad, d.velocity_rps))
        t_dis = self.t + DISARM_S
        while d.armed and self.t < t_dis:
            self.tick(i, 0.0, False, False)
        spin_v = [(t, p, v) for ph, t, p, v in rec if ph == "spin"]
        spin_s = [(t, p) for t, p, _v in spin_v]
        coast_s = [(t, p) for ph, t, p, _v in rec if ph in ("coast", "end")]
        if coast_s:
            spin_s.append(coast_s[0])  # sampled after the last torque tick: the end of the spin
        return spin_check(
            side,
            cfg,
            T,
            self.robot.j_wheel_kgm2,
            ([t for t, _ in spin_s], [p for _, p in spin_s]),
            ([t for t, _ in coast_s], [p for _, p in coast_s]),
            tuple(list(c) for c in zip(*spin_v)) if spin_v else None,
        )

    def identify_spins(self) -> Check:
        """The wheels-up identification (docs/identify.md): each wheel in turn armed and driven through
        ``tools.identify_runs.SPIN_SCRIPT`` (torques scaled to this bring-up's spin torque where the
        drive's limit is smaller), every tick recorded (IMU pitch and rate, both wheels' positions, the
        commands) and written to ``self.identify`` as a bus log of the twip frames (``twip identify``
        reads it, whatever the drives' profile)."""
        import numpy as np

        from .identify import Samples
        from .identify_log import write_log
        from .identify_runs import SPIN_SCRIPT

        rows: list[tuple] = []
        imu = self.serial if self.serial is not None else self.loop.imu
        peak = max(abs(tq) for _d, tq in SPIN_SCRIPT)
        for i in (0, 1):
            d, scale = self.drives[i], min(1.0, self.rf.drives[i].torque_limit_nm * 0.5 / peak)
            t_end = self.t + ARM_TIMEOUT_S
            while not d.armed:
                self.tick(i, 0.0, False, True)
                if self.t > t_end:
                    return Check("identify", False, f"the {SIDES[i]} drive did not arm within {ARM_TIMEOUT_S:g} s")
            for dur, tq in ((SETTLE_S, 0.0),) + SPIN_SCRIPT:
                for _ in range(self.ticks_for(dur)):
                    cmd = tq * scale
                    self.tick(i, cmd, True, True)
                    pos = (self.drives[0].position_rad, self.drives[1].position_rad)
                    tau = (cmd, 0.0) if i == 0 else (0.0, cmd)
                    rows.append((self.t, imu.pitch_rad, imu.pitch_rate_rps, *pos, *tau))
            t_dis = self.t + DISARM_S
            while d.armed and self.t < t_dis:
                self.tick(i, 0.0, False, False)
        a = np.asarray(rows, dtype=float)
        empty = np.zeros(0)
        s = Samples(
            self.period,
            a[:, 0] - a[0, 0],
            a[:, 1],
            a[:, 2],
            a[:, 3],
            a[:, 4],
            a[:, 5],
            a[:, 6],
            empty.astype(int),
            empty,
            True,
        )
        path = write_log(s, self.identify)
        return Check(
            "identify", True, f"{len(rows)} ticks of wheels-up spins recorded to {path} (twip identify reads it)"
        )

    @staticmethod
    def _fresh(got: int, i: int) -> bool:
        return bool(got & (FB_R if i == 0 else FB_L))

    def _imu_angles(self) -> tuple[float, float | None, tuple | None]:
        """(pitch, roll or None, the serial sensor's own (x, y) angles or None)."""
        s = self.serial
        if s is None:
            return self.loop.imu.pitch_rad, None, None
        a = s.parser.angle_rad
        return s.pitch_rad, s.roll_rad, (a[0], a[1])

    def _sample_imu(self, seconds: float) -> list:
        out = []
        for _ in range(self.ticks_for(seconds)):
            self.tick()
            out.append(self._imu_angles())
        return out

    def tilt(self) -> Check:
        self.wait_operator("tilt the robot forward (its top toward the front) by 10-20 deg and hold it")
        base = self._sample_imu(0.1)
        n = len(base)
        p0 = sum(b[0] for b in base) / n
        r0 = None if base[0][1] is None else sum(b[1] for b in base) / n
        x0 = None if base[0][2] is None else tuple(sum(b[2][a] for b in base) / n for a in (0, 1))

        def delta():
            p, r, raw = self._imu_angles()
            return p - p0, None if r0 is None else r - r0, None if x0 is None else (raw[0] - x0[0], raw[1] - x0[1])

        best = delta()
        t_start = self.t
        while self.t - t_start < TILT_WATCH_S:
            self.tick()
            now = delta()
            dp, dr = now[0], now[1] or 0.0
            if max(abs(dp), abs(dr)) > max(abs(best[0]), abs(best[1] or 0.0)):
                best = now  # the largest movement seen decides when the watch times out
            if abs(dp) > TILT_RAD or (abs(dr) > TILT_RAD and abs(dp) < AXIS_RAD):
                # decided: the numbers once the tilt is held (the pitch rate down again)
                self._until(lambda: abs(self.loop.imu.pitch_rate_rps) < HELD_RPS, SETTLE_WAIT_S, 0.1)
                best = delta()
                break
        return tilt_check(self.rf.imu.profile, self.rf.imu.mount, best[0], best[1], best[2], self.t - t_start)

    def turn(self, i: int) -> Check:
        side = SIDES[i]
        t_end = self.t + STILL_WAIT_S
        while self.t < t_end and any(abs(d.velocity_rps) > STILL_RPS for d in self.drives):
            self.tick()
        self.wait_operator(
            f"turn the {side} wheel forward (the top of the tyre toward the front) a quarter turn by hand"
        )
        self.tick()
        b0, b1 = self.drives[i].position_rad, self.drives[1 - i].position_rad
        t_start = self.t
        ds = do = 0.0
        while self.t - t_start < TURN_WATCH_S:
            self.tick()
            ds = self.drives[i].position_rad - b0
            do = self.drives[1 - i].position_rad - b1
            if abs(ds) > TURN_RAD or abs(do) > TURN_RAD:
                # decided: the whole turn, once the hand has let go (the wheels still again)
                self._until(lambda: all(abs(d.velocity_rps) < STILL_RPS for d in self.drives), SETTLE_WAIT_S)
                ds = self.drives[i].position_rad - b0
                do = self.drives[1 - i].position_rad - b1
                break
        return turn_check(side, self.rf.drives, ds, do, self.t - t_start)

    def _until(self, done: Callable[[], bool], seconds: float, hold_s: float = 0.05) -> None:
        """Tick (drives disarmed) until ``done()`` has held for ``hold_s``, at most ``seconds``."""
        t_end = self.t + seconds
        since = None
        while self.t < t_end:
            self.tick()
            if not done():
                since = None
            elif since is None:
                since = self.t
            elif self.t - since >= hold_s:
                return

    def close(self) -> None:
        """Close the serial IMU's port (the bus is the caller's)."""
        if self.serial is not None:
            self.serial.close()
            self.serial = None

    def report(self) -> dict:
        return {
            "file": str(self.rf.path),
            "ok": exit_code(self.checks) == 0,
            "exit": exit_code(self.checks),
            "torque_nm": self.torques,
            "spin_s": self.spin_s,
            "clock": "wall" if self.realtime else "lockstep",
            "ticks": self.k,
            "checks": [asdict(c) for c in self.checks],
        }


def summary_lines(checks) -> list[str]:
    """The failures with their fixes, and the count."""
    bad = [c for c in checks if not c.ok]
    out = []
    if bad:
        out.append("to change:" if any(c.key for c in bad) else "failed:")
        for c in bad:
            out.append("  " + c.line()[6:])
    out.append(f"bringup: {len(checks) - len(bad)} of {len(checks)} checks passed")
    return out


def stdin_prompt() -> Callable[[str], Any] | None:
    """``input`` when stdin is a terminal, else None (no prompts)."""
    return input if sys.stdin is not None and sys.stdin.isatty() else None
