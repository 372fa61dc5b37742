"""The ``cubemars-mit`` drive profile: CubeMars / T-Motor AK-series actuators in MIT ("force control")
mode over classic CAN, host side. Written from the manufacturer's published documents and the
public reference code; never tried on hardware (docs/devices/cubemars.md says what that leaves open).

Sources (each number below names the one it comes from):

[M]   CubeMars, "AK Series Actuator Driver Manual V1.0.8", section 5.3 "MIT power mode communication
      protocol", pp. 48-51, https://www.manualshelf.com/manual/cubemars/ak80-64-kv80/
      ak80-64-ak-series-actuator-driver-manual-v1-0-8-english-somali/page-48.html (and page-49 .. -51).
[BK]  Ben Katz, motor controller firmware (the MIT mini-cheetah controller the AK drivers descend from):
      github.com/bgkatz/motorcontrol, Core/Src/can.c (pack_reply, unpack_cmd), Core/Src/math_ops.c
      (float_to_uint, uint_to_float), Core/Src/foc.c (torque_control), Core/Src/fsm.c (CAN timeout),
      Core/Src/stm32f4xx_it.c (CAN receive handler).
[BKm] The same author's earlier mbed firmware ("HobbyKing Cheetah" v1.x, main.cpp onMsgReceived and
      the 40 kHz loop), read through the code index in a public port; the index did not name the repo.
[DF]  DFKI underactuated lab, github.com/dfki-ric-underactuated-lab/mini-cheetah-tmotor-python-can,
      src/motor_driver/canmotorlib.py: per-firmware-version parameter sets ("Working parameters for
      AK80-9 V2.0 firmware", ...).
[TC]  Neurobionics lab, github.com/neurobionics/TMotorCANControl, src/TMotorCANControl/mit_can.py:
      MIT_Params per model, error codes, 6- or 8-byte replies, the wrap of every returned value.
[AF]  forum.arduino.cc/t/cubemars-ak-80-9-not-responding/1359855: an AK80-9's setup menu dump,
      "set_can_time_out CAN Timeout (cycles)(0 = none) 0 100000 0" and "CAN Master ID ... 0".
[SC]  "AK Series Dynamical Modular Instruction", https://www.scribd.com/document/726909219/AK-series:
      "AK80-9 ... 80 stands for motor size and 9 stands for reduction ratio"; "integrated planetary
      gear reducer, encoder and driver".

Frames (all verified against [M] and [BK]; standard 11-bit IDs, 1 Mbit/s per [M] "CAN Speed: 1 MHZ"):

* To the motor, ID = the motor's CAN ID (default 1 [M] "Identifier: set motor ID (default: 1)"), 8 bytes:
  the special frames ``FF FF FF FF FF FF FF FC`` enter motor mode, ``..FD`` exit it, ``..FE`` set the
  present position to zero [M p.48]; any other 8 bytes are a command, big-endian bit fields
  position 16 | velocity 12 | Kp 12 | Kd 12 | torque 12: byte0-1 position, byte2 + high nibble of byte3
  velocity, low nibble of byte3 + byte4 Kp, byte5 + high nibble of byte6 Kd, low nibble of byte6 + byte7
  torque [M p.49 table, BK unpack_cmd]. (The manual's own pack_cmd sample writes ``kp_int>>8`` into byte6
  where ``t_int>>8`` belongs [M p.51]: a typo; the table and [BK] agree on the torque nibble.)
* From the motor, ID = the master ID (default 0: [BK] ``tx_header.StdId = CAN_MASTER``, ``CAN_MASTER = 0``
  when unset; [AF] "CAN Master ID ... 0"; [M] "Identifier: 0X00+ Drive ID"), one reply to every frame the
  motor receives on its ID, specials included [BKm, BK]: byte0 the motor's ID, then position 16 |
  velocity 12 | torque 12 (bytes 1-5), and on some firmware byte6 temperature, byte7 error code [M p.49
  lists DATA[6] "Motor temperature" and DATA[7] "An error code" under "DLC: 6 bytes"; [DF] reads 6 bytes
  and notes the AK10-9 V1.1 "also sends back temperature data and an error code"; [TC] accepts 6 or 8].
  Several motors answer on the same ID, so the reply is matched on byte0.

The reply's third field is torque, not current: [BK] packs ``i_q*KT*GR`` over ``-I_MAX*KT*GR ..
I_MAX*KT*GR`` and [TC] decodes it over T_MIN..T_MAX ("the Tmotor 'current' which is really a torque
estimate"). So ``torque_nm`` is decoded directly; the torque constants in the table are information only.
Position, velocity and torque are of the output shaft, after the built-in planetary gear: [BK] divides
the rotor angle and velocity by GR and multiplies the torque by GR, and the ranges of [M] are output
figures (AK80-64: +-144 Nm, +-8 rad/s). ``gear`` below is therefore an *extra*, external ratio (default 1).

Integer maps, [BK] math_ops.c: ``float_to_uint(x) = (int)((x - min) * ((1<<bits) - 1) / span)``, a C cast,
i.e. truncation toward zero, with the clamping done before it ([M] p.50 pack_cmd's fminf/fmaxf;
[M]'s float_to_uint clamps inside too). ``uint_to_float(i) = i * span / ((1<<bits) - 1) + min``. [M]'s own
float_to_uint multiplies by ``(1<<bits)/span`` instead: one count too many at the top, so x = max packs
to 2^bits and overflows into the neighbouring field (position: reads back as min). Not used here.
Truncation biases every value by half an LSB downwards on average; zero torque has no code of its own
(AK80-9: 0 Nm packs to 2047, which the motor reads as -4.4 mNm).

The motor reports position only within +-P_MAX: [BK] packs the multi-turn angle unclamped and the
byte stores keep the low 16 bits, so the code wraps modulo 2^16 (one wrap = 65536 LSB = 25.00038 rad
for +-12.5 rad); [TC] confirms it on AK hardware ("The TMotor will wrap around to -max at the limits for
all values it returns!!"). :class:`CubeMarsDrive` unwraps by the shortest 16-bit difference, so it is
continuous as long as the motor moves less than half a wrap (12.5 rad output) between two replies.
Velocity and torque wrap the same way past their ranges; that cannot be undone from one reply.

What the protocol cannot tell (no E2E): there is no CRC beyond CAN's own and no sequence counter or
timestamp, so a stuck, delayed or replayed reply is indistinguishable from a fresh one except by
plausibility (``max_velocity_rps``) or consistency checks the host adds itself; a reply carries no
motor-mode flag either. Watchdog: the firmware has a "CAN Timeout (cycles)(0 = none)" setting [BK fsm.c,
BKm: kp = kd = t_ff = 0 after that many 40 kHz cycles without a frame]; the one AK80-9 dump found [AF]
shows it at 0 = none, and [M] says nothing of it. Assume none: if the host dies, the motor keeps applying
the last command (the last torque, in torque-only use) until it is powered off or sent the exit frame.

Hot path: :meth:`CubeMarsDrive.command` writes into one preallocated 8-byte ``bytearray`` and
:meth:`CubeMarsDrive.on_reply` into preallocated attributes (slots): no buffer, message or container per
call, only the number objects of the values themselves, so the heap does not grow (tests/test_cubemars.py
measures 10,000 calls with tracemalloc).

The profile (``--drives cubemars-mit``, :mod:`hal.drives`): :class:`CubeMarsWheel` is the loop's drive
object around one :class:`CubeMarsDrive`; ``make_drive``, ``bus_ids``, ``bus_messages``,
``record_commands`` and ``DEFAULT_BITRATE`` are the profile's functions for :mod:`hal.drives`. They
take the model from ``DriveConfig.model`` (the robot file's ``[drives] model``, ``--drive-model``),
which the profile requires: a model read with another's ranges scales every value (an AK60-6 driven
as an AK80-9 applies 15/18 of each torque). :data:`DEFAULT_MODEL` is only the default of the
classes below, for tools and tests that build them directly.

* IDs: the motor ID is ``DriveConfig.node_id`` (commands and special frames go there); the reply comes on
  the motor's *master ID*, which this profile requires to be :func:`master_id_for` (motor ID + 8: motors
  1 and 2 answer on 9 and 10). Every motor has its own master ID, so each drive reads one reply ID of
  its own and the loop routes by ID, as for every other drive. The master ID is a setting of the motor
  (its serial setup menu, reached with CubeMars' R-Link and upper computer: "m  CAN Master ID  0  127"
  in [BK] fsm.c ``enter_setup_state``, stored by ``process_user_input`` 'm', "VALUES NOT ACTIVE UNTIL
  POWER CYCLE!"; [AF] shows the same line, "CAN Master ID 0 127 0", on an AK80-9): it must be set on
  each motor before use, or no reply reaches the firmware (WAIT_DEVICES times out). 0..127 only, so
  a master ID of ``0x080 | motor ID`` is impossible.
* Arming (the host's enable accepted in READY, or BALANCING): a zero-torque command, the enter
  frame, zero-torque commands until a reply has come after the enter frame (then ``armed``), then
  the torque command every tick.
  The enter frame is sent again when no reply has come within ``ARM_RETRY_S``.
* The device wait (WAIT_DEVICES, :meth:`CubeMarsWheel.wait_frame`): zero torque, the exit frame
  2 ms later, then the exit frame every 100 ms as the probe (each one answered).
* Disarming (any other state): a zero-torque command, then the exit frame, then zero-torque commands
  (dropped by a motor that is off [BKm]; zero torque if it is still on). The exit frame is sent again
  every ``DISARM_REPEAT_TICKS`` ticks until a reply has come after it (the motor received it: it
  answers every frame). No reply field says whether the motor is in motor mode, so "off" is never
  read back; a reply after the exit frame is the best evidence there is.
* Feedback: each reply answers the previous tick's frame, so the feedback a tick collects is one
  period old (the twip drive answers the tick's own Sync). ``take`` returns 4: fresh feedback and
  the drive's sign of life (the motor has no heartbeat of its own).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

import can

from .dbc import dbc_path
from .drives import BaseProfile
from .e2e import NoE2E
from .protocol import DriveState

if TYPE_CHECKING:
    from hal.catalogue import DeviceSpec, Judgement
    from hal.drives import DoctorContext, DriveConfig, DriveEnv

__all__ = [
    "AkModel",
    "MODELS",
    "DEFAULT_MODEL",
    "ENTER_FRAME",
    "EXIT_FRAME",
    "ZERO_FRAME",
    "SPECIAL_FRAMES",
    "ERROR_CODES",
    "REPLY_LENGTHS",
    "POSITION_BITS",
    "FIELD_BITS",
    "get_model",
    "float_to_uint",
    "uint_to_float",
    "pack_command",
    "unpack_reply",
    "is_special",
    "CubeMarsDrive",
    "CUBEMARS_DBC",
    "MASTER_ID_OFFSET",
    "master_id_for",
    "cubemars_database",
    "reply_codec",
    "NoE2E",
    "CubeMarsWheel",
    "make_drive",
    "bus_ids",
    "bus_messages",
    "record_commands",
    "filter_alias_ids",
    "DEFAULT_BITRATE",
    "PROFILE",
]

#: [M] "CAN Speed: 1 MHZ"
DEFAULT_BITRATE = 1_000_000
CUBEMARS_DBC = dbc_path("cubemars-mit.dbc")
#: master ID (the reply's CAN ID) = motor ID + MASTER_ID_OFFSET, set on each motor by the user
MASTER_ID_OFFSET = 8
MAX_CAN_ID = 0x7F  # [BK] fsm.c setup menu: "CAN ID 0 127", "CAN Master ID 0 127"
ARM_RETRY_S = 0.5
DISARM_REPEAT_TICKS = 10
#: the device wait (no ticks): the exit frame this long after the zero command, s, and then as the
#: probe every WAIT_PROBE_S (a heartbeat period)
WAIT_EXIT_AFTER_S = 0.002
WAIT_PROBE_S = 0.1

#: [M p.48] "Enter motor control mode {0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0XFC}", "Exit ... 0XFD",
#: "Set the current position of the motor to 0 ... 0XFE"; sent to the motor's own CAN ID.
ENTER_FRAME = b"\xff\xff\xff\xff\xff\xff\xff\xfc"
EXIT_FRAME = b"\xff\xff\xff\xff\xff\xff\xff\xfd"
ZERO_FRAME = b"\xff\xff\xff\xff\xff\xff\xff\xfe"
SPECIAL_FRAMES = (ENTER_FRAME, EXIT_FRAME, ZERO_FRAME)

#: [TC] MIT_Params['ERROR_CODES'] (byte7 of an 8-byte reply). Not in [M]: unverified against CubeMars.
ERROR_CODES = {
    0: "no error",
    1: "over temperature",
    2: "over current",
    3: "over voltage",
    4: "under voltage",
    5: "encoder fault",
    6: "phase current unbalance (hardware may be damaged)",
}

REPLY_LENGTHS = (6, 8)  # [M]/[DF]: 6 bytes; [M] table, [DF] AK10-9 V1.1, [TC]: 8 with temperature and error
POSITION_BITS = 16
FIELD_BITS = 12  # velocity, Kp, Kd, torque [M p.49, BK]
_P_N = (1 << POSITION_BITS) - 1  # 65535
_F_N = (1 << FIELD_BITS) - 1  # 4095
_P_WRAP = 1 << POSITION_BITS
_P_HALF = 1 << (POSITION_BITS - 1)
_KP_RANGE = (0.0, 500.0)  # [M p.50] "Kp range 0-500"; [BK] KP_MAX 500 default; [DF], [TC] likewise
_KD_RANGE = (0.0, 5.0)  # [M p.50] "Kd range 0-5"; [BK] KD_MAX 5 default; [DF], [TC] likewise
_TORQUE_SPECIAL_MIN = 0xFFC  # torque codes 0xFFC..0xFFE with every other field all ones = a special frame
_TORQUE_SPECIAL_AVOID = 0xFFB


@dataclass(frozen=True)
class AkModel:
    """One model's (and firmware version's) MIT-mode integer ranges, output-shaft units.

    ``p_*`` rad, ``v_*`` rad/s, ``t_*`` Nm, ``kp_*`` Nm/rad, ``kd_*`` Nm s/rad. ``internal_gear`` and
    ``kt_nm_per_a`` are information only (nothing here scales by them). ``source`` cites the numbers.
    """

    name: str
    p_min: float
    p_max: float
    v_min: float
    v_max: float
    t_min: float
    t_max: float
    kp_min: float
    kp_max: float
    kd_min: float
    kd_max: float
    internal_gear: float
    kt_nm_per_a: float | None
    source: str

    @property
    def p_lsb(self) -> float:
        """Position LSB (rad): span / 65535."""
        return (self.p_max - self.p_min) / _P_N

    @property
    def v_lsb(self) -> float:
        return (self.v_max - self.v_min) / _F_N

    @property
    def t_lsb(self) -> float:
        return (self.t_max - self.t_min) / _F_N

    @property
    def kp_lsb(self) -> float:
        return (self.kp_max - self.kp_min) / _F_N

    @property
    def kd_lsb(self) -> float:
        return (self.kd_max - self.kd_min) / _F_N

    @property
    def p_wrap(self) -> float:
        """One wrap of the reported position (rad): 65536 LSB, a hair over the span ([BK] wraps the code)."""
        return _P_WRAP * self.p_lsb


def _model(name, p, v, t, gear, kt, source, kp=_KP_RANGE, kd=_KD_RANGE) -> AkModel:
    return AkModel(name, -p, p, -v, v, -t, t, kp[0], kp[1], kd[0], kd[1], gear, kt, source)


_M = "[M] p.50 table"
_TC_KT = "Kt from [TC] 'Kt_TMotor' (\"from TMotor website (actually 1/Kvll)\")"
_GEAR = "gear ratio from the name [SC]"

#: Every model and firmware version found, keyed by name. Plain names are [M]'s V1.0.8 table (the one
#: the manufacturer publishes); "-V1", "-V1.1", "-V2" are [DF]'s per-firmware "working parameters".
#: Where [M] and [TC] disagree it is said; [M] wins.
MODELS: dict[str, AkModel] = {
    m.name: m
    for m in (
        _model("AK10-9", 12.5, 50.0, 65.0, 9.0, 0.16, f"{_M}; same in [TC] and [DF] AK10_9_V1p1; {_TC_KT}; {_GEAR}"),
        _model(
            "AK60-6",
            12.5,
            45.0,
            15.0,
            6.0,
            0.068,
            f"{_M} (its AK60-6 column: speed -45..45, torque -15..15); [TC] MIT_Params['AK60-6'] has speed "
            "-50..50 and the same torque; no other CubeMars document with the ranges found: [M] used "
            f"(docs/devices/cubemars.md section 3); {_TC_KT}; {_GEAR}",
        ),
        _model("AK70-10", 12.5, 50.0, 25.0, 10.0, 0.095, f"{_M}; same in [TC]; {_TC_KT}; {_GEAR}"),
        _model("AK70-10-V1.1", 12.5, 50.0, 24.0, 10.0, 0.095, f"[DF] AK70_10_V1p1_params (torque +-24); {_TC_KT}"),
        _model("AK80-6", 12.5, 76.0, 12.0, 6.0, 0.091, f"{_M}; same in [TC] and [DF] AK80_6_V2_PARAMS; {_TC_KT}"),
        _model("AK80-6-V1", 95.5, 45.0, 18.0, 6.0, 0.091, f"[DF] AK80_6_V1_PARAMS (position +-95.5); {_TC_KT}"),
        _model("AK80-6-V1.1", 12.5, 22.5, 12.0, 6.0, 0.091, f"[DF] AK80_6_V1p1_PARAMS; {_TC_KT}"),
        _model("AK80-9", 12.5, 50.0, 18.0, 9.0, 0.091, f"{_M}; same in [TC]; {_TC_KT}; {_GEAR}"),
        _model("AK80-9-V1.1", 12.5, 22.5, 18.0, 9.0, 0.091, f"[DF] AK80_9_V1p1_PARAMS; {_TC_KT}"),
        _model("AK80-9-V2", 12.5, 25.64, 18.0, 9.0, 0.091, f"[DF] AK80_9_V2_PARAMS; {_TC_KT}"),
        _model(
            "AK80-64",
            12.5,
            8.0,
            144.0,
            64.0,
            0.119,
            f"{_M} (column headed 'AK80-80' in the AK80-64 manual); same in [TC] 'AK80-64'; {_TC_KT}; "
            f"{_GEAR} ([TC] has GEAR_RATIO 80.0: unresolved, information only)",
        ),
    )
}
DEFAULT_MODEL = "AK80-9"


def get_model(model: str | AkModel) -> AkModel:
    """A model by name (see :data:`MODELS`), or the given :class:`AkModel` itself."""
    if isinstance(model, AkModel):
        return model
    try:
        return MODELS[model]
    except KeyError:
        raise ValueError(f"unknown AK model {model!r}; known: {', '.join(MODELS)}") from None


def float_to_uint(x: float, x_min: float, x_max: float, bits: int) -> int:
    """[BK] math_ops.c float_to_uint after the pack_cmd clamp: clamp to [x_min, x_max], then
    ``int((x - x_min) * (2^bits - 1) / span)`` (truncation, as the C cast). NaN packs as x_min."""
    if not x >= x_min:  # also NaN
        x = x_min
    elif x > x_max:
        x = x_max
    return int((x - x_min) * ((1 << bits) - 1) / (x_max - x_min))


def uint_to_float(x_int: int, x_min: float, x_max: float, bits: int) -> float:
    """[BK] math_ops.c uint_to_float: ``x_int * span / (2^bits - 1) + x_min``."""
    return x_int * (x_max - x_min) / ((1 << bits) - 1) + x_min


def is_special(data) -> bool:
    """True if ``data`` is one of the three special frames (enter, exit, zero)."""
    return (
        len(data) == 8
        and data[0] == data[1] == data[2] == data[3] == data[4] == data[5] == data[6] == 0xFF
        and 0xFC <= data[7] <= 0xFE
    )


def pack_command(buf, model: AkModel, p_des: float, v_des: float, kp: float, kd: float, t_ff: float) -> int:
    """Pack one MIT command (output-shaft units) into ``buf[0:8]`` in place; returns how many of the five
    values had to be clamped to the model's range (or NaN replaced by the range's minimum).

    Layout [M p.49, BK unpack_cmd]: byte0-1 position, byte2 + byte3[7:4] velocity, byte3[3:0] + byte4 Kp,
    byte5 + byte6[7:4] Kd, byte6[3:0] + byte7 torque. The one command that would read as a special frame
    (every field at its maximum and the torque code 0xFFC..0xFFE) is sent with torque code 0xFFB instead
    (1 to 3 LSB lower) and counted as clamped.
    """
    m = model
    clamped = (
        (not m.p_min <= p_des <= m.p_max)
        + (not m.v_min <= v_des <= m.v_max)
        + (not m.kp_min <= kp <= m.kp_max)
        + (not m.kd_min <= kd <= m.kd_max)
        + (not m.t_min <= t_ff <= m.t_max)
    )
    p = float_to_uint(p_des, m.p_min, m.p_max, POSITION_BITS)
    v = float_to_uint(v_des, m.v_min, m.v_max, FIELD_BITS)
    k_p = float_to_uint(kp, m.kp_min, m.kp_max, FIELD_BITS)
    k_d = float_to_uint(kd, m.kd_min, m.kd_max, FIELD_BITS)
    t = float_to_uint(t_ff, m.t_min, m.t_max, FIELD_BITS)
    if p == _P_N and v == _F_N and k_p == _F_N and k_d == _F_N and _TORQUE_SPECIAL_MIN <= t <= 0xFFE:
        t = _TORQUE_SPECIAL_AVOID
        clamped += 1
    buf[0] = p >> 8
    buf[1] = p & 0xFF
    buf[2] = v >> 4
    buf[3] = ((v & 0xF) << 4) | (k_p >> 8)
    buf[4] = k_p & 0xFF
    buf[5] = k_d >> 4
    buf[6] = ((k_d & 0xF) << 4) | (t >> 8)
    buf[7] = t & 0xFF
    return clamped


def unpack_reply(data, model: AkModel) -> tuple[int, float, float, float, int | None, int | None]:
    """Decode one reply (6 or 8 bytes) without state: (motor id, position rad within +-P_MAX,
    velocity rad/s, torque Nm, temperature or None, error code or None). Allocates: for tools and tests;
    the hot path is :meth:`CubeMarsDrive.on_reply`."""
    if len(data) not in REPLY_LENGTHS:
        raise ValueError(f"an MIT reply has 6 or 8 bytes, got {len(data)}")
    m = model
    p = (data[1] << 8) | data[2]
    v = (data[3] << 4) | (data[4] >> 4)
    t = ((data[4] & 0xF) << 8) | data[5]
    temp = data[6] if len(data) == 8 else None
    err = data[7] if len(data) == 8 else None
    return (
        data[0],
        uint_to_float(p, m.p_min, m.p_max, POSITION_BITS),
        uint_to_float(v, m.v_min, m.v_max, FIELD_BITS),
        uint_to_float(t, m.t_min, m.t_max, FIELD_BITS),
        temp,
        err,
    )


class CubeMarsDrive:
    """One AK motor in MIT mode, torque-only, seen by the wheel controller.

    ``direction`` (+1/-1) and ``gear`` (an external ratio after the motor's output shaft, default 1)
    are applied in one place, the three factors set in ``__init__``: wheel angle = direction * motor
    angle / gear, wheel velocity likewise, wheel torque = direction * gear * motor torque.

    Attributes after each accepted reply (wheel side): ``position_rad`` (unwrapped, continuous),
    ``velocity_rps``, ``torque_nm`` (the motor's torque estimate, see the module docstring),
    ``temperature_c`` and ``error_code`` (-1 when the reply had 6 bytes), ``raw_position`` (the last
    16-bit code). Counters: ``replies`` (accepted), ``bad_length``, ``wrong_id``, ``out_of_range``
    (|velocity| beyond ``max_velocity_rps``, wheel side; default the model's range, i.e. never),
    ``clamped`` (commands outside the model's torque range, NaN included).
    """

    __slots__ = (
        "model",
        "motor_id",
        "frame_id",
        "reply_id",
        "direction",
        "gear",
        "max_velocity_rps",
        "enter_frame",
        "exit_frame",
        "zero_frame",
        "buf",
        "_k_motion",
        "_k_torque",
        "_k_torque_inv",
        "_p_min",
        "_p_span",
        "_v_min",
        "_v_span",
        "_t_min",
        "_t_max",
        "_t_span",
        "_t_scale",
        "primed",
        "raw_position",
        "counts",
        "position_rad",
        "velocity_rps",
        "torque_nm",
        "temperature_c",
        "error_code",
        "replies",
        "bad_length",
        "wrong_id",
        "out_of_range",
        "clamped",
    )

    def __init__(
        self,
        model: str | AkModel = DEFAULT_MODEL,
        motor_id: int = 1,
        master_id: int = 0,
        direction: int = 1,
        gear: float = 1.0,
        max_velocity_rps: float | None = None,
    ) -> None:
        if direction not in (1, -1):
            raise ValueError(f"direction must be +1 or -1, got {direction!r}")
        if not gear > 0:
            raise ValueError(f"gear must be positive, got {gear!r}")
        if not 0 <= motor_id <= 0x7F or not 0 <= master_id <= 0x7F:  # [BK] setup menu: IDs 0..127
            raise ValueError(f"CAN IDs are 0..127, got motor {motor_id}, master {master_id}")
        m = get_model(model)
        self.model = m
        self.motor_id = motor_id
        self.frame_id = motor_id  # commands and special frames go to the motor's ID [M]
        self.reply_id = master_id  # replies come on the master ID [BK], byte0 = motor_id
        self.direction = direction
        self.gear = float(gear)
        # the one place where motor side becomes wheel side
        self._k_motion = direction / self.gear  # angle, velocity
        self._k_torque = direction * self.gear  # torque
        self._k_torque_inv = 1.0 / self._k_torque
        self.max_velocity_rps = (
            max(abs(m.v_min), abs(m.v_max)) / self.gear if max_velocity_rps is None else max_velocity_rps
        )
        self.enter_frame = ENTER_FRAME
        self.exit_frame = EXIT_FRAME
        self.zero_frame = ZERO_FRAME
        self._p_min, self._p_span = m.p_min, m.p_max - m.p_min
        self._v_min, self._v_span = m.v_min, m.v_max - m.v_min
        self._t_min, self._t_max, self._t_span = m.t_min, m.t_max, m.t_max - m.t_min
        self._t_scale = float(_F_N)
        # the command frame: p_des = v_des = kp = kd = 0 are fixed, only the torque nibble + byte change
        self.buf = bytearray(8)
        pack_command(self.buf, m, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.replies = self.bad_length = self.wrong_id = self.out_of_range = self.clamped = 0
        self.reset()

    def reset(self) -> None:
        """Forget the reply history: the next reply starts the unwrapping afresh. Call it after sending
        :attr:`zero_frame` (the reported position jumps to 0 there) or after a long silence."""
        self.primed = False
        self.raw_position = 0
        self.counts = 0
        self.position_rad = 0.0
        self.velocity_rps = 0.0
        self.torque_nm = 0.0
        self.temperature_c = -1
        self.error_code = -1

    def command(self, torque_nm: float) -> bytearray:
        """The MIT frame for wheel torque ``torque_nm`` (p_des = v_des = Kp = Kd = 0, t_ff = the motor
        torque, clamped to the model's range; NaN commands zero): the same preallocated 8-byte buffer
        every call, to send on :attr:`frame_id`."""
        t = torque_nm * self._k_torque_inv
        if not t >= self._t_min:  # below the range, or NaN
            if t != t:
                t = 0.0
            else:
                t = self._t_min
            self.clamped += 1
        elif t > self._t_max:
            t = self._t_max
            self.clamped += 1
        code = int((t - self._t_min) * self._t_scale / self._t_span)  # float_to_uint, [BK]
        buf = self.buf
        buf[6] = code >> 8  # Kd's low nibble is 0
        buf[7] = code & 0xFF
        return buf

    def on_reply(self, data) -> bool:
        """Take the data of a frame received on :attr:`reply_id`; False (and counted) if it has the wrong
        length, another motor's ID in byte0, or an implausible velocity. Nothing is changed then."""
        n = len(data)
        if n != 6 and n != 8:
            self.bad_length += 1
            return False
        if data[0] != self.motor_id:
            self.wrong_id += 1
            return False
        d4 = data[4]
        velocity = (((data[3] << 4) | (d4 >> 4)) * self._v_span / _F_N + self._v_min) * self._k_motion
        if not -self.max_velocity_rps <= velocity <= self.max_velocity_rps:
            self.out_of_range += 1
            return False
        raw = (data[1] << 8) | data[2]
        if self.primed:
            d = (raw - self.raw_position) % _P_WRAP
            if d >= _P_HALF:
                d -= _P_WRAP
            self.counts += d
        else:
            self.counts = raw
            self.primed = True
        self.raw_position = raw
        self.position_rad = (self.counts * self._p_span / _P_N + self._p_min) * self._k_motion
        self.velocity_rps = velocity
        self.torque_nm = (((d4 & 0xF) << 8 | data[5]) * self._t_span / _F_N + self._t_min) * self._k_torque
        if n == 8:
            self.temperature_c = data[6]
            self.error_code = data[7]
        else:
            self.temperature_c = -1
            self.error_code = -1
        self.replies += 1
        return True


# -- the cubemars-mit drive profile (hal.drives) --------------------------------------------------
_DRIVE_OFF, _DRIVE_TORQUE, _DRIVE_FAULT = int(DriveState.OFF), int(DriveState.TORQUE), int(DriveState.FAULT)
# arming steps
_ARM_IDLE, _ARM_ZEROED, _ARM_WAIT, _ARM_DONE = 0, 1, 2, 3


def master_id_for(motor_id: int) -> int:
    """The master ID (the CAN ID of the replies) this profile requires of motor ``motor_id``:
    ``motor_id + MASTER_ID_OFFSET``, to be set on the motor ("CAN Master ID" of its setup menu)."""
    m = int(motor_id) + MASTER_ID_OFFSET
    if not 1 <= int(motor_id) <= MAX_CAN_ID - MASTER_ID_OFFSET:
        raise ValueError(
            f"CubeMars motor ID {motor_id!r}: 1..{MAX_CAN_ID - MASTER_ID_OFFSET} (its master ID, motor ID + "
            f"{MASTER_ID_OFFSET}, must fit the motor's 0..{MAX_CAN_ID})"
        )
    return m


def filter_alias_ids(motor_id: int) -> tuple[int, ...]:
    """The other standard IDs that [BK]'s receive filter would also take for motor ``motor_id``'s own:
    its mask compares the low 7 bits of the ID only (can.c ``can_rx_init``: ``FilterMaskIdHigh=0xFFF``
    over ``CAN_ID<<5``), and every frame that passes is a command (no ID or length check in the
    handler). [BKm] compares all 11 bits. Which one T-Motor's firmware does is not known
    (docs/devices/cubemars.md, section 10)."""
    return tuple(int(motor_id) + 128 * k for k in range(1, 16))


def cubemars_database(motor_id: int, master_id: int | None = None, model: str | AkModel | None = None) -> Any:
    """``dbc/cubemars-mit.dbc`` with the command on ``motor_id`` and the reply on ``master_id``
    (default :func:`master_id_for`), its factors those of ``model`` (default the file's, AK80-9's:
    ``(max - min) / (2^bits - 1)`` and ``min`` per field)."""
    from .dbc import load_database

    master = master_id_for(motor_id) if master_id is None else int(master_id)
    db = load_database(CUBEMARS_DBC)
    db.get_message_by_name("AkMitCmd").frame_id = int(motor_id)
    db.get_message_by_name("AkMitReply").frame_id = master
    if model is not None:
        from cantools.database.conversion import BaseConversion

        m = get_model(model)
        ranges = {
            "Position": (m.p_min, m.p_max),
            "Velocity": (m.v_min, m.v_max),
            "Torque": (m.t_min, m.t_max),
            "Kp": (m.kp_min, m.kp_max),
            "Kd": (m.kd_min, m.kd_max),
        }
        for msg in db.messages:
            for sig in msg.signals:
                field = sig.name.rpartition("_")[2]
                if field in ranges:
                    lo, hi = ranges[field]
                    sig.conversion = BaseConversion.factory(scale=(hi - lo) / ((1 << sig.length) - 1), offset=lo)
                    sig.minimum, sig.maximum = lo, hi
    db.refresh()
    return db


def reply_codec(motor_id: int, master_id: int | None = None, model: str | AkModel | None = None) -> Any:
    """The compiled codec (:class:`hal.codec.MessageCodec`) of the reply on ``master_id``: what the
    simulator's fault injector takes for the twip drive's feedback frames (sim_bus/faults.py)."""
    from .codec import CodecSet

    return CodecSet(cubemars_database(motor_id, master_id, model), names=("AkMitReply",))["AkMitReply"]


def _message(aid: int, data: bytearray) -> can.Message:
    # python-can keeps a bytearray it is given (no copy): writing into ``data`` changes the frame
    return can.Message(arbitration_id=aid, is_extended_id=False, data=data, dlc=len(data))


class CubeMarsWheel:
    """Firmware side of one AK motor in MIT mode, torque only (module docstring, "The profile").

    The loop's drive interface: ``read_ids`` (the master ID) / ``tx_ids`` (the motor ID),
    ``take(aid, data, k8)``, ``command(torque_nm, tick, on, arm)``, ``disarm_now(tick)``,
    ``probe()``, ``missed_tick()``; the supervisor reads ``position_rad``, ``velocity_rps``,
    ``state`` (the DBC's DriveState: OFF until armed, TORQUE when armed, FAULT while the reply's
    error code is nonzero) and ``armed``. Every frame is one of four preallocated messages (the
    torque command, zero torque, enter, exit): nothing is built per call.

    Direction, gear and the torque limit are applied in :meth:`_torque` and in the
    :class:`CubeMarsDrive` it holds, nowhere else.
    """

    TAKE_NONE, TAKE_REPLY = 0, 4
    #: its feedback is the reply to each command: its rate is the loop's (hal.odrive's is cyclic)
    feedback_cyclic = False
    #: never refuses to be armed (hal.odrive's may: a control mode read back wrong)
    refused = 0
    __slots__ = (
        "side",
        "motor_id",
        "master_id",
        "model",
        "direction",
        "gear_ratio",
        "torque_limit_nm",
        "max_rate",
        "rate_hz",
        "retry_ticks",
        "drive",
        "read_ids",
        "tx_ids",
        "reply_id",
        "cmd_msg",
        "zero_msg",
        "enter_msg",
        "exit_msg",
        "disarm_sequence",
        "position_rad",
        "velocity_rps",
        "torque_meas_nm",
        "temperature_c",
        "faults",
        "state",
        "armed",
        "arm_step",
        "arm_wait",
        "maybe_on",
        "disarm_step",
        "disarm_wait",
        "exit_wait",
        "next_wait_s",
        "updates",
        "rejected",
        "out_of_range",
        "stale",
        "status_updates",
        "arm_requests",
        "exits",
        "checker",
    )

    def __init__(
        self,
        side: str,
        motor_id: int,
        direction: int = 1,
        gear_ratio: float = 1.0,
        torque_limit_nm: float = 12.0,
        max_wheel_rate_rps: float = 300.0,
        rate_hz: float = 500.0,
        model: str | AkModel = DEFAULT_MODEL,
        master_id: int | None = None,
    ) -> None:
        if side not in ("R", "L"):
            raise ValueError(f"side must be 'R' or 'L', got {side!r}")
        if not (torque_limit_nm > 0.0 and torque_limit_nm < float("inf")):
            raise ValueError(f"CubeMars {side} torque_limit_nm: a finite number > 0 N m, got {torque_limit_nm!r}")
        self.side = side
        self.motor_id = int(motor_id)
        self.master_id = master_id_for(motor_id) if master_id is None else int(master_id)
        if self.master_id == self.motor_id:
            raise ValueError(f"CubeMars {side}: the master ID must differ from the motor ID {motor_id}")
        m = get_model(model)
        self.model = m
        self.direction = int(direction)
        self.gear_ratio = float(gear_ratio)
        self.torque_limit_nm = float(torque_limit_nm)
        self.max_rate = float(max_wheel_rate_rps)
        self.rate_hz = float(rate_hz)
        self.retry_ticks = max(2, int(round(ARM_RETRY_S * self.rate_hz)))
        # the plausible wheel rate, or what the model can report, whichever is lower
        v_model = max(abs(m.v_min), abs(m.v_max)) / self.gear_ratio
        self.drive = d = CubeMarsDrive(
            m, self.motor_id, self.master_id, self.direction, self.gear_ratio, min(self.max_rate, v_model)
        )
        self.reply_id = self.master_id
        self.read_ids = frozenset((self.master_id,))
        self.tx_ids = frozenset((self.motor_id,))
        zero = bytearray(8)
        pack_command(zero, m, 0.0, 0.0, 0.0, 0.0, 0.0)  # Kp = Kd = 0: moves nothing, on or off
        self.cmd_msg = _message(self.motor_id, d.buf)  # d.command() rewrites the torque bytes in place
        self.zero_msg = _message(self.motor_id, zero)
        self.enter_msg = _message(self.motor_id, bytearray(ENTER_FRAME))
        self.exit_msg = _message(self.motor_id, bytearray(EXIT_FRAME))
        #: the frames a last disarm should send, in order (zero torque, then exit): see disarm_now
        self.disarm_sequence = (self.zero_msg, self.exit_msg)
        self.updates = self.rejected = self.out_of_range = self.stale = self.status_updates = 0
        self.arm_requests = self.exits = 0
        self.checker = NoE2E()
        self.reset()

    def reset(self) -> None:
        self.drive.reset()
        self.position_rad = self.velocity_rps = self.torque_meas_nm = 0.0
        self.temperature_c = -1
        self.faults = 0
        self.state = _DRIVE_OFF
        self.armed = False
        self.arm_step = _ARM_IDLE
        self.arm_wait = 0
        #: the motor may be in motor mode (unknown at start: a previous host may have left it on)
        self.maybe_on = True
        self.disarm_step = 0
        self.disarm_wait = 0
        self.exit_wait = False
        self.next_wait_s = 0.0  # the device wait's next frame (perf_counter s)

    # -- receive ------------------------------------------------------------------------------
    def take(self, aid: int, data, k8: int) -> int:
        """One frame on the master ID: 4 (TAKE_REPLY: fresh feedback and the drive's sign of life)
        or 0 (not this drive's, or rejected: wrong length, another motor's ID, implausible velocity;
        counted in ``rejected`` / ``out_of_range``)."""
        if aid != self.reply_id:
            return 0
        d = self.drive
        if not d.on_reply(data):
            self.rejected = d.bad_length + d.wrong_id
            self.out_of_range = d.out_of_range
            return 0
        self.updates += 1
        self.position_rad = d.position_rad
        self.velocity_rps = d.velocity_rps
        self.torque_meas_nm = d.torque_nm
        self.temperature_c = d.temperature_c
        # every reply answers a frame sent before it (one per frame): this one came after the exit
        # (or enter) frame of an earlier tick
        self.exit_wait = False
        err = d.error_code
        if err > 0:
            self.faults = err
            self.state = _DRIVE_FAULT
            self.armed = False
            if self.arm_step == _ARM_DONE:
                self.arm_step = _ARM_IDLE  # armed again from the zero command once the error is gone
        else:
            self.faults = 0
            if self.arm_step == _ARM_WAIT:
                self.arm_step = _ARM_DONE
                self.armed = True
            self.state = _DRIVE_TORQUE if self.armed else _DRIVE_OFF
        return 4

    def missed_tick(self) -> None:
        """A tick without fresh feedback: nothing to track (no alive counter)."""

    # -- send ---------------------------------------------------------------------------------
    def _torque(self, torque_nm: float) -> can.Message:
        lim = self.torque_limit_nm
        t = lim if torque_nm > lim else (-lim if torque_nm < -lim else torque_nm)  # NaN passes: drive sends 0
        self.drive.command(t)  # direction, gear, the model's range: into cmd_msg's bytes
        return self.cmd_msg

    def describe(self) -> str:
        """The drive in a message."""
        return f"cubemars-mit motor {self.motor_id}"

    def rate_hint(self, period_ms: float) -> str:
        return "each command is answered by one reply: check the bus (twip doctor)"

    def wait_frame(self, now: float) -> can.Message | None:
        """The device wait's frame at ``now`` (perf_counter s), or None: a zero-torque command first
        (a motor left on by a killed host stops pushing), the exit frame right after it, then the
        exit frame every ``WAIT_PROBE_S``: it keeps the motor off whatever another program did and
        makes it reply (its sign of life; the motor answers every frame)."""
        if now < self.next_wait_s:
            return None
        if self.maybe_on:
            self.maybe_on = False
            self.armed = False
            self.arm_step = _ARM_IDLE
            self.next_wait_s = now + WAIT_EXIT_AFTER_S
            return self.zero_msg
        self.next_wait_s = now + WAIT_PROBE_S
        self.disarm_step = 2  # the exit is out: command() repeats it until a reply (exit_wait)
        self.exit_wait = True
        self.disarm_wait = DISARM_REPEAT_TICKS
        self.exits += 1
        return self.exit_msg

    def probe(self) -> can.Message:
        """A frame that moves nothing and makes the motor reply (WAIT_DEVICES): zero torque with
        Kp = Kd = 0, dropped by a motor that is off [BKm], zero torque by one that is on."""
        return self.zero_msg

    def disarm_now(self, tick: int) -> can.Message:
        """The last frame of a run: the exit frame (the motor off). The zero-torque command that
        should precede it (``disarm_sequence``) cannot go with it: the loop sends one frame here. If
        the last command was a torque, a motor that keeps its command across exit [BKm] applies it
        again at its next enter until the next zero command (one tick of this profile's arming)."""
        self.arm_step = _ARM_IDLE
        self.armed = False
        self.maybe_on = False
        self.exit_wait = True
        self.exits += 1
        self.state = _DRIVE_FAULT if self.faults else _DRIVE_OFF
        return self.exit_msg

    def command(self, torque_nm: float, tick: int, on: bool, arm: bool = False) -> can.Message:
        """The one frame of this tick: the wheel torque while ``on`` and armed; else the next step
        of arming (``arm``: the firmware is READY or BALANCING) or of disarming."""
        if arm:
            if self.armed:
                return self._torque(torque_nm) if on else self.zero_msg
            self.disarm_step = 0
            step = self.arm_step
            if step == _ARM_IDLE:  # zero first: a motor already on (unknown) stops pushing
                self.arm_step = _ARM_ZEROED
                self.arm_requests += 1
                self.maybe_on = True
                return self.zero_msg
            if step == _ARM_ZEROED:
                self.arm_step = _ARM_WAIT
                self.arm_wait = self.retry_ticks
                self.exit_wait = False
                return self.enter_msg
            # waiting for a reply after the enter frame (take() arms)
            self.arm_wait -= 1
            if self.arm_wait <= 0:
                self.arm_step = _ARM_IDLE  # no reply in time: zero and enter again
            return self.zero_msg
        self.arm_step = _ARM_IDLE
        if self.armed or self.maybe_on:
            # zero torque before the exit: the motor must not keep a torque command [DF, BKm]
            self.armed = False
            self.maybe_on = False
            self.state = _DRIVE_FAULT if self.faults else _DRIVE_OFF
            self.disarm_step = 1
            return self.zero_msg
        if self.disarm_step == 1:
            self.disarm_step = 2
            self.exit_wait = True
            self.disarm_wait = DISARM_REPEAT_TICKS
            self.exits += 1
            return self.exit_msg
        if self.exit_wait:  # no reply since the exit frame: send it again now and then
            self.disarm_wait -= 1
            if self.disarm_wait <= 0:
                self.disarm_wait = DISARM_REPEAT_TICKS
                self.exits += 1
                return self.exit_msg
        return self.zero_msg


# -- the profile (hal.drives) -------------------------------------------------------------------
def _config_model(config: DriveConfig) -> AkModel:
    """The model of ``config`` (hal.drives.DriveConfig refuses a cubemars-mit drive without one)."""
    if config.model is None:
        raise ValueError(f"cubemars-mit drive: no model given (one of {', '.join(MODELS)})")
    return get_model(config.model)


def make_drive(side: str, config: DriveConfig, max_wheel_rate_rps: float, rate_hz: float) -> CubeMarsWheel:
    """The firmware's drive for ``config`` (hal.drives.DriveConfig, profile cubemars-mit): node_id is
    the motor ID, ``model`` the motor's model (its ranges)."""
    c = config
    return CubeMarsWheel(
        side,
        c.node,
        c.direction,
        c.gear_ratio,
        c.torque_limit_nm,
        max_wheel_rate_rps,
        rate_hz,
        model=_config_model(c),
    )


def bus_ids(config: DriveConfig) -> tuple[int, int]:
    """The motor ID (commands, special frames) and its master ID (replies)."""
    return (int(config.node), master_id_for(config.node))


def bus_messages(config: DriveConfig) -> list:
    """The command and the reply as cantools messages, named for hal.busload's per-tick rule:
    ``CubeMars<id>_Set_Input_Torque`` (one frame per tick: torque, zero, enter or exit) and
    ``CubeMars<id>_Get_Encoder_Estimates`` (its reply)."""
    db = cubemars_database(config.node, model=config.model)
    cmd, rep = db.get_message_by_name("AkMitCmd"), db.get_message_by_name("AkMitReply")
    cmd.name = f"CubeMars{config.node}_Set_Input_Torque"
    rep.name = f"CubeMars{config.node}_Get_Encoder_Estimates"
    return [cmd, rep]


def record_commands(config: DriveConfig, side: str) -> dict:
    """{motor ID: payload -> wheel torque (N m)}: t_ff times direction and gear (this profile sends
    Kp = Kd = 0), over the configured model's torque range; the enter, exit and zero frames share
    the ID and command no torque: 0.0."""
    m = _config_model(config)
    k = config.direction * config.gear_ratio

    def torque(data, m=m, k=k) -> float:
        if len(data) != 8:
            raise ValueError(f"an MIT command has 8 bytes, got {len(data)}")
        if is_special(data):
            return 0.0
        return uint_to_float(((data[6] & 0xF) << 8) | data[7], m.t_min, m.t_max, FIELD_BITS) * k

    return {int(config.node): torque}


def doctor_device(config: DriveConfig, side: str, ctx: DoctorContext) -> DeviceSpec:
    """The doctor's catalogue entry of a CubeMars motor: the command on its motor ID (listed under
    the firmware), the reply on its master ID (one per command; its error code by its ``VAL_``
    name, its first byte the motor ID), and the judgement of replies against commands."""
    from .catalogue import CLOCK_REPLY, DeviceSpec, Expect, MsgSpec, value_names
    from .codec import CodecSet

    master = master_id_for(config.node)
    db = cubemars_database(config.node, master)
    codecs = CodecSet(db)
    key = f"CubeMars motor {config.node_id}"
    reply = db.get_message_by_name("AkMitReply")
    dev = DeviceSpec(
        key,
        f"cubemars-mit drive {side}, master ID {master}",
        config.profile,
        True,
        kind="cubemars",
        side=side,
        info={"motor_id": config.node_id, "master_id": master, "errors": value_names(reply, "AkMitReply_Error")},
        judge_signal=_doctor_signal,
        judge_device=_doctor_verdict,
        hint=_doctor_hint,
    )
    cmd = db.get_message_by_name("AkMitCmd")
    fw = ctx.fw
    ctx.add(
        fw, MsgSpec(cmd.frame_id, f"AkMitCmd to motor {config.node_id}", fw.key, None, "command", codecs["AkMitCmd"])
    )
    ctx.add(
        dev,
        MsgSpec(
            reply.frame_id,
            f"AkMitReply on master ID {master}",
            key,
            Expect(CLOCK_REPLY, period_ticks=1.0, why="one reply per command, a command every Sync"),
            "feedback",
            codecs["AkMitReply"],
            ("AkMitReply_Error",),
            (("motor_id", 0),),
        ),
    )
    dev.info["cmd_id"] = cmd.frame_id
    return dev


def _doctor_verdict(
    dev: DeviceSpec, count_of: Callable[[int], int], n_sync: int, heard: int, v: Judgement, rows: list
) -> str | None:
    """Replies against the commands heard (one reply per command); a motor nothing commands is
    unverified, not missing."""
    from .catalogue import MIN_EXPECTED_FRAMES, TOLERANCE

    n_cmd = count_of(dev.info["cmd_id"])
    n_rep = count_of(next(s.frame_id for s in dev.messages))
    if n_cmd >= MIN_EXPECTED_FRAMES and n_rep < n_cmd * (1.0 - TOLERANCE):
        v.problem(f"wrong rate: {n_rep} replies to {n_cmd} commands (one reply per command expected)")
    if rows:
        rows[0]["commands"] = n_cmd
    if not heard and n_sync < 2:
        v.note("answers commands only, and nothing commands it (no Sync on the bus: no firmware)")
        return "unverified"
    return None


def _doctor_signal(dev: DeviceSpec, sig: str, values: dict, latest: Any, count: int, v: Judgement, state: dict) -> bool:
    if sig == "AkMitReply_Error":
        names = dev.info["errors"]
        state["error"] = names.get(latest, f"unknown {latest}")
        for r, c in {r: c for r, c in values.items() if r}.items():
            v.problem(f"in error: AkMitReply_Error {names.get(r, f'unknown code {r}')} in {c} of {count} replies")
    elif sig == "motor_id":
        other = sorted(r for r in values if r != dev.info["motor_id"])
        if other:
            v.note(f"replies on master ID {dev.info['master_id']} from motor IDs {other} too")
    else:
        return False
    return True


def _doctor_hint(dev: DeviceSpec, aid: int, lengths: dict, first_bytes: Any) -> str | None:
    """An unknown ID that looks like this motor's reply on the wrong master ID."""
    if aid <= MAX_CAN_ID and dev.info["motor_id"] in first_bytes and set(lengths) <= set(REPLY_LENGTHS):
        return (
            f"looks like the reply of CubeMars motor {dev.info['motor_id']} on master ID {aid}; "
            f"the profile needs master ID {dev.info['master_id']} (docs/devices/cubemars.md)"
        )
    return None


class CubeMarsProfile(BaseProfile):
    """``cubemars-mit``: a CubeMars AK motor per wheel in MIT mode."""

    name = "cubemars-mit"
    #: motors 6 and 7 (master IDs 14 and 15): no twip ID shares their low 7 bits, which the
    #: reference firmware's receive filter alone compares (filter_alias_ids)
    default_nodes = (6, 7)
    #: a 7-bit ID, and 0 is the master ID the motors answer on by default
    node_range = (1, MAX_CAN_ID)
    node_what = "CubeMars motor ID"
    default_bitrate = DEFAULT_BITRATE
    models = tuple(MODELS)

    def make_drive(self, side: str, config: DriveConfig, env: DriveEnv) -> CubeMarsWheel:
        return make_drive(side, config, env.max_wheel_rate_rps, env.rate_hz)

    def bus_ids(self, config: DriveConfig) -> tuple[int, int]:
        return bus_ids(config)

    def filter_alias_ids(self, config: DriveConfig) -> tuple[int, ...]:
        return filter_alias_ids(config.node)

    def bus_messages(self, config: DriveConfig) -> list:
        return bus_messages(config)

    def record_commands(self, config: DriveConfig, side: str) -> dict:
        return record_commands(config, side)

    def dbc_name(self) -> str:
        return CUBEMARS_DBC.name

    def doctor_device(self, config: DriveConfig, side: str, ctx: DoctorContext) -> DeviceSpec:
        return doctor_device(config, side, ctx)


PROFILE = CubeMarsProfile()
