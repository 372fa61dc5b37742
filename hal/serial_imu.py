"""Serial IMUs behind the CAN ``Imu``'s attributes: WitMotion WT901/JY901 and BNO08x UART-RVC.

Two parsers turn a byte stream into sensor-frame samples: :class:`WitMotionParser` (11-byte
``0x55`` packets) and :class:`BnoRvcParser` (19-byte ``0xAA 0xAA`` frames). :class:`SerialImu`
opens the port with pyserial, polls it without blocking, maps the sensor's axes to the body frame
(:class:`Mounting`) and exposes ``pitch_rad``, ``pitch_rate_rps``, ``yaw_rate_rps``, ``updates``,
``rejected`` and ``out_of_range`` as :class:`hal.devices.Imu` does. The simulator's side (encoders
from body truth, the boot banner, a pseudo-terminal) is ``sim_bus/serial_imu.py``; the profiles,
their sources, the costs of the derived rate and what was never tried on hardware (all of it) are
in ``docs/devices/serial-imu.md``.

Body frame (``docs/model.md`` section 1): x forward, y left (along the axle), z up; pitch positive
with the top leaning forward (a right-hand rotation about +y), yaw positive turning left (about
+z); angles in rad, rates in rad/s.

Sources, cited by key next to each number below (copies read in the stored public corpora):

- [WT901] WitMotion, "WT901 Datasheet v20-0702": 5.1.2 Acceleration Output, 5.1.3 Angular
  Velocity Output, 5.1.4 Angle Output (with its coordinate-system note), 5.2.8 Return Content.
  http://38.142.81.21:8001/manual/witmotion/9-axis-sensor/specification-sheet-english/page-11.html
  (page-12.html, page-21.html: the same document).
- [HWT905] WitMotion, HWT905-TTL "Protocol", https://docs.wit-motion.com/guides/high-precision/hwt905-ttl/protocol
  (the same packets and formulas; temperature ``/100`` degC).
- [WITSDK] WitMotion's own parser, github.com/WITMOTION/WitStandardProtocol_JY901,
  ``Linux_C/normal/wit_c_sdk.c`` (``WitSerialDataIn``, ``__CaliSum``, ``CopeWitData``) and
  ``Linux_C/normal/REG.h`` (packet types ``WIT_TIME`` 0x50 ... ``WIT_GSA`` 0x5A, ``WIT_REGVALUE``
  0x5F), commit e8f4e3a.
- [WT901MAN] WitMotion, "WT901 manual v0513", 2.4.2 Output Rate,
  https://www.easymanua.ls/wit/wt901/manual?p=21 (10 Hz default, 200 Hz highest, 9600 baud default).
- [BNO080DS] Hillcrest Laboratories, "BNO080 Datasheet" 1000-3927, October 2017: 1.3.5.1 UART-RVC
  operation, 1.3.5.2 UART-RVC protocol (Figure 1-25 and its example message), 4 BNO080
  Orientation, 5.1 BNO080 in UART-RVC mode.
  https://www.manualshelf.com/manual/sparkfun-electronics/sen-14686/data-sheet-english/page-21.html
  and http://38.142.81.21:8001/manual/sparkfun-electronics/sparkfun-vr-imu-breakout-board-bno080-qwiic/data-sheet-english/page-20.html
  (page-21, page-40, page-43).
- [ADARVC] Adafruit, github.com/adafruit/Adafruit_CircuitPython_BNO08x_RVC,
  ``adafruit_bno08x_rvc.py`` at 96b4c29 (``_parse_frame``: ``unpack_from("<BhhhhhhBBBB")`` after
  the header, ``sum(frame[0:16]) % 256``, 0.01 deg, 0.0098067 m/s^2 per mg).

Hot path: every buffer is allocated in ``__init__``; ``feed`` walks the bytes by index and
``poll`` reads into a preallocated bytearray (tests/test_serial_imu.py measures zero net heap
growth over 10,000 frames).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import serial  # pyserial

from .e2e import NoE2E
from .protocol import ImuStatus

_IMU_OK = int(ImuStatus.OK)

__all__ = [
    "X",
    "Y",
    "Z",
    "G_STANDARD_MPS2",
    "WitMotionParser",
    "BnoRvcParser",
    "Mounting",
    "Profile",
    "WITMOTION",
    "BNO08X_RVC",
    "PROFILES",
    "SerialImu",
]

#: sensor axis indices of the parsers' 3-element lists (``angle_rad``, ``rate_rps``, ...)
X, Y, Z = 0, 1, 2
_DEG = math.pi / 180.0

# --- WitMotion (WT901 / JY901 family) -------------------------------------------------------------
WIT_HEADER = 0x55  # [WT901] 5.1.2-5.1.4: every packet starts 0x55
WIT_LEN = 11  # [WT901] 5.1.2-5.1.4: 0x55, type, 4 int16 (L, H), SUM
WIT_ACC, WIT_GYRO, WIT_ANGLE = 0x51, 0x52, 0x53  # [WT901] 5.1.2, 5.1.3, 5.1.4
#: packet types a second byte may have: 0x50 time ... 0x5A satellites, 0x5F register value [WITSDK] REG.h
WIT_TYPES = tuple(range(0x50, 0x5B)) + (0x5F,)
#: g in the WitMotion formulas: "g is Gravity acceleration, 9.8m/s2" [WT901] 5.1.2
WIT_G_MPS2 = 9.8
WIT_ACC_MPS2_PER_LSB = 16.0 / 32768.0 * WIT_G_MPS2  # a = raw/32768*16g [WT901] 5.1.2
WIT_GYRO_RPS_PER_LSB = 2000.0 / 32768.0 * _DEG  # w = raw/32768*2000 deg/s [WT901] 5.1.3
WIT_ANGLE_RAD_PER_LSB = 180.0 / 32768.0 * _DEG  # angle = raw/32768*180 deg [WT901] 5.1.4
WIT_TEMP_C_PER_LSB = 0.01  # T = raw/100 degC in 0x51 and 0x52 [WT901] 5.1.2, 5.1.3; [HWT905]

# --- BNO08x UART-RVC -------------------------------------------------------------------------------
RVC_HEADER = 0xAA  # "prefixed with a 0xAAAA header" [BNO080DS] 1.3.5.2
RVC_LEN = 19  # "The 19-byte message" [BNO080DS] 1.3.5.2
RVC_PERIOD_S = 0.01  # "transmits the following data at a rate of 100Hz" [BNO080DS] 1.3.5.2
RVC_BAUD = 115200  # "115200 b/s, 8 data bits, 1 stop bit and no parity" [BNO080DS] 1.3.5.1
RVC_RAD_PER_LSB = 0.01 * _DEG  # yaw, pitch, roll "in 0.01 deg increments" [BNO080DS] 1.3.5.2; [ADARVC]
#: acceleration "presented in mg" [BNO080DS] 1.3.5.2; 1 mg = 9.80665e-3 m/s^2 (standard gravity;
#: [ADARVC] uses 0.0098067, the datasheet's own example gives -371 mg = -3.638 m/s^2)
G_STANDARD_MPS2 = 9.80665
RVC_MPS2_PER_LSB = G_STANDARD_MPS2 / 1000.0
_HALF_TURN_CDEG = 18000  # 180 deg in 0.01 deg: yaw and roll range +-180 deg [BNO080DS] 1.3.5.2


def _i16(fb: bytearray, i: int) -> int:
    """Little-endian int16 at ``fb[i]`` (low byte first, [WT901] 5.1.2 note; LSB, MSB [BNO080DS])."""
    v = fb[i] | (fb[i + 1] << 8)
    return v - 65536 if v > 32767 else v


def _wrap_cdeg(d: int) -> int:
    """An angle difference in 0.01 deg into [-180, 180) deg: unwraps yaw and roll across +-180."""
    d %= 36000
    return d - 36000 if d >= _HALF_TURN_CDEG else d


def _table(values) -> bytes:
    t = bytearray(256)
    for v in values:
        t[v] = 1
    return bytes(t)


class _FrameParser:
    """Fixed-length frames: header hunt, assembly in a preallocated bytearray, checksum, resync.

    Counters (never reset by :meth:`reset`):

    - ``frames``: frames whose checksum verified (any type);
    - ``checksum_errors``: assembled frames whose checksum failed (and that were not torn);
    - ``torn``: a rejected frame that held the header of the next frame, when that next frame then
      verified (the frame was cut short by a new one), and a frame start still pending when the
      line went silent (:meth:`drop_partial`);
    - ``garbage_bytes``: bytes skipped while hunting for a header (a boot banner counts here);
      bytes of a rejected frame are not counted again;
    - ``samples``: complete samples decoded (what ``feed`` returns the increments of).

    Resync: the bytes of a rejected frame after its first byte are scanned again for a header (as
    WitMotion's own parser does, [WITSDK] ``WitSerialDataIn``), so a frame that starts inside a
    torn or corrupted one is not lost.
    """

    __slots__ = ("frame", "n", "frames", "checksum_errors", "garbage_bytes", "torn", "samples", "_suspect")

    LENGTH = 0  # frame length, bytes
    HEADER = 0  # first header byte
    SECOND = b""  # 256-entry table: 1 where a byte may follow the first header byte

    def __init__(self) -> None:
        self.frame = bytearray(self.LENGTH)
        self.n = 0  # bytes of the frame assembled so far
        self.frames = 0
        self.checksum_errors = 0
        self.garbage_bytes = 0
        self.torn = 0
        self.samples = 0
        self._suspect = False  # the last rejected frame held the start of the frame now assembling

    def feed(self, buf, n: int, start: int = 0) -> int:
        """Consume ``n`` bytes of ``buf`` from ``start``; returns how many samples completed."""
        done = 0
        push = self._push
        for i in range(start, start + n):
            done += push(buf[i], True)
        return done

    def drop_partial(self) -> bool:
        """The line went silent with a frame half assembled: drop it (counted); True if one was."""
        k = self.n
        if k == 0:
            return False
        self.n = 0
        if self._suspect:
            self._suspect = False
            self.checksum_errors += 1  # the rejected frame that held this start
        elif k == 1:
            self.garbage_bytes += 1  # a lone first header byte from the stream
        if k >= 2:
            self.torn += 1  # a whole header and part of a frame: incomplete at silence
        return True

    @property
    def pending(self) -> int:
        """Bytes of a frame assembled and waiting for the rest."""
        return self.n

    def _push(self, b: int, counted: bool) -> int:
        k = self.n
        fb = self.frame
        if k == 0:
            if b == self.HEADER:
                fb[0] = b
                self.n = 1
            elif counted:
                self.garbage_bytes += 1
            return 0
        if k == 1:
            if self.SECOND[b]:
                fb[1] = b
                self.n = 2
                return 0
            self.n = 0  # the first byte was no header after all
            if self._suspect:
                self._suspect = False
                self.checksum_errors += 1  # it was the last byte of a rejected frame
            elif counted:
                self.garbage_bytes += 1
            return self._push(b, counted)  # b may start a header itself
        fb[k] = b
        k += 1
        if k < self.LENGTH:
            self.n = k
            return 0
        self.n = 0
        return self._complete()

    def _complete(self) -> int:
        fb = self.frame
        if self._checksum_ok(fb):
            if self._suspect:
                self._suspect = False
                self.torn += 1  # the rejected frame before was cut short by this good one
            self.frames += 1
            return self._decode(fb)
        if self._suspect:
            self.checksum_errors += 1  # the previous rejected frame: the frame it held failed too
            self._suspect = False
        for j in range(1, self.LENGTH):  # rescan in place: writes never overtake reads
            self._push(fb[j], False)
        if self.n:
            self._suspect = True  # decided when the frame now started completes
        else:
            self.checksum_errors += 1
        return 0

    def _checksum_ok(self, fb: bytearray) -> bool:
        raise NotImplementedError

    def _decode(self, fb: bytearray) -> int:
        raise NotImplementedError


class WitMotionParser(_FrameParser):
    """WitMotion WT901/JY901 serial output: 11-byte packets 0x55, type, 4 int16 LE, SUM.

    Outputs, sensor frame, updated together when a sample completes: ``accel_mps2[X|Y|Z]``,
    ``gyro_rps[X|Y|Z]`` (also as ``rate_rps``), ``angle_rad[X|Y|Z]`` = roll (about x), pitch (about
    y), yaw (about z) [WT901] 5.1.4; ``temperature_c`` (the 0x51 packet's 4th word, /100 degC
    [WT901] 5.1.2) and ``version`` (the 0x53 packet's 4th word, "Version=(VH<<8)|VL" [WT901]
    5.1.4; the JY61/BWT61CL documents call it temperature instead).

    Sample rule: the sensor sends its packets in each output cycle in type order (0x51, 0x52,
    0x53, then 0x54 ... as enabled by RSW, default 0x51-0x54 [WT901] 5.2.8). A good packet whose
    type is not above the previous good packet's type starts a new cycle. A sample completes when a
    good angle packet (0x53) arrives and the cycle's acceleration (0x51) and angular-rate (0x52)
    packets arrived before it; an angle packet without them counts in ``incomplete`` and changes no
    output. Other packet types verify and count in ``frames`` and are otherwise ignored.
    """

    __slots__ = (
        "accel_mps2",
        "gyro_rps",
        "rate_rps",
        "angle_rad",
        "temperature_c",
        "version",
        "rate_valid",
        "incomplete",
        "_seen",
        "_last_type",
        "_raw",
    )

    LENGTH = WIT_LEN
    HEADER = WIT_HEADER
    SECOND = _table(WIT_TYPES)
    NEED = 0b11  # acceleration and angular rate before the angle

    def __init__(self) -> None:
        super().__init__()
        self.accel_mps2 = [0.0, 0.0, 0.0]
        self.gyro_rps = [0.0, 0.0, 0.0]
        self.rate_rps = self.gyro_rps  # the same list: a measured rate
        self.angle_rad = [0.0, 0.0, 0.0]
        self.temperature_c = 0.0
        self.version = 0
        self.rate_valid = True  # a gyro: every sample has its rate
        self.incomplete = 0
        self._raw = [0, 0, 0, 0, 0, 0, 0]  # staged ax, ay, az, wx, wy, wz, temperature (LSB)
        self.reset()

    def reset(self) -> None:
        """Forget the half-assembled frame and cycle (counters and outputs stay)."""
        self.n = 0
        self._suspect = False
        self._seen = 0
        self._last_type = 0xFF

    def _checksum_ok(self, fb: bytearray) -> bool:
        # SUM = low byte of 0x55 + type + the 8 data bytes [WT901] 5.1.2-5.1.4; [WITSDK] __CaliSum(buf, 10)
        s = 0
        for j in range(10):
            s = (s + fb[j]) & 0xFF
        return s == fb[10]

    def _decode(self, fb: bytearray) -> int:
        t = fb[1]
        if t <= self._last_type:
            self._seen = 0  # a new output cycle
        self._last_type = t
        raw = self._raw
        if t == WIT_ACC:  # [WT901] 5.1.2: AxL AxH AyL AyH AzL AzH TL TH
            raw[0] = _i16(fb, 2)
            raw[1] = _i16(fb, 4)
            raw[2] = _i16(fb, 6)
            raw[6] = _i16(fb, 8)
            self._seen |= 0b01
        elif t == WIT_GYRO:  # [WT901] 5.1.3: wxL wxH wyL wyH wzL wzH TL TH
            raw[3] = _i16(fb, 2)
            raw[4] = _i16(fb, 4)
            raw[5] = _i16(fb, 6)
            self._seen |= 0b10
        elif t == WIT_ANGLE:  # [WT901] 5.1.4: RollL RollH PitchL PitchH YawL YawH VL VH
            complete = self._seen & self.NEED == self.NEED
            self._seen = 0
            if not complete:
                self.incomplete += 1
                return 0
            a, w, ang = self.accel_mps2, self.gyro_rps, self.angle_rad
            a[0] = raw[0] * WIT_ACC_MPS2_PER_LSB
            a[1] = raw[1] * WIT_ACC_MPS2_PER_LSB
            a[2] = raw[2] * WIT_ACC_MPS2_PER_LSB
            w[0] = raw[3] * WIT_GYRO_RPS_PER_LSB
            w[1] = raw[4] * WIT_GYRO_RPS_PER_LSB
            w[2] = raw[5] * WIT_GYRO_RPS_PER_LSB
            ang[0] = _i16(fb, 2) * WIT_ANGLE_RAD_PER_LSB
            ang[1] = _i16(fb, 4) * WIT_ANGLE_RAD_PER_LSB
            ang[2] = _i16(fb, 6) * WIT_ANGLE_RAD_PER_LSB
            self.temperature_c = raw[6] * WIT_TEMP_C_PER_LSB
            self.version = fb[8] | (fb[9] << 8)  # Version=(VH<<8)|VL [WT901] 5.1.4
            self.samples += 1
            return 1
        return 0


class BnoRvcParser(_FrameParser):
    """BNO08x UART-RVC: 19-byte frames 0xAA 0xAA, index, yaw, pitch, roll, ax, ay, az, 3 reserved, Csum.

    Layout [BNO080DS] 1.3.5.2 Figure 1-25 (and [ADARVC] ``unpack_from("<BhhhhhhBBBB")``): byte 2
    index (u8, +1 per report), 3-4 yaw, 5-6 pitch, 7-8 roll (int16 LE, 0.01 deg; yaw "rotation
    around the Z-axis", range +-180; pitch around Y, +-90; roll around X, +-180; applied in the
    order yaw, pitch, roll), 9-14 x/y/z acceleration (int16 LE, mg), 15-17 reserved ("currently
    set to zero"; a third-party driver names 15 and 16 motion intent and motion request), 18
    checksum = low byte of the sum of bytes 2..17 ("The Index, yaw, pitch, roll, acceleration and
    reserved data bytes are added"; [ADARVC] ``sum(frame[0:16]) % 256`` after the header).

    Outputs, sensor frame: ``angle_rad[X|Y|Z]`` = roll, pitch, yaw; ``accel_mps2[X|Y|Z]``;
    ``index``, ``reserved`` (bytes 15, 16, 17).

    The frame carries no angular rate. ``rate_rps[X|Y|Z]`` is the difference of successive samples
    over the index difference times the nominal period 0.01 s (yaw and roll unwrapped across
    +-180 deg, in exact 0.01 deg integers); an index jump of d > 1 counts d - 1 in
    ``lost_samples``. ``rate_valid`` is False for the first sample and after a jump of 0 or of
    more than ``max_gap_samples`` (``reprimes`` counts those): no rate is derived across them.
    """

    __slots__ = (
        "angle_rad",
        "rate_rps",
        "accel_mps2",
        "index",
        "reserved",
        "rate_valid",
        "lost_samples",
        "reprimes",
        "max_gap_samples",
        "period_s",
        "_primed",
        "_last",
    )

    LENGTH = RVC_LEN
    HEADER = RVC_HEADER
    SECOND = _table((RVC_HEADER,))

    def __init__(self, max_gap_samples: int = 10, period_s: float = RVC_PERIOD_S) -> None:
        if not 1 <= max_gap_samples <= 255:
            raise ValueError(f"max_gap_samples must be in 1..255 (the index is 8 bits), got {max_gap_samples}")
        super().__init__()
        self.max_gap_samples = max_gap_samples
        self.period_s = period_s
        self.angle_rad = [0.0, 0.0, 0.0]
        self.rate_rps = [0.0, 0.0, 0.0]
        self.accel_mps2 = [0.0, 0.0, 0.0]
        self.reserved = [0, 0, 0]
        self.index = 0
        self.lost_samples = 0
        self.reprimes = 0
        self._last = [0, 0, 0, 0]  # index, roll, pitch, yaw (raw) of the previous sample
        self.reset()

    def reset(self) -> None:
        """Forget the half-assembled frame and the previous sample (counters and outputs stay)."""
        self.n = 0
        self._suspect = False
        self._primed = False
        self.rate_valid = False

    def _checksum_ok(self, fb: bytearray) -> bool:
        s = 0
        for j in range(2, 18):  # index through the last reserved byte [BNO080DS] 1.3.5.2; [ADARVC]
            s = (s + fb[j]) & 0xFF
        return s == fb[18]

    def _decode(self, fb: bytearray) -> int:
        idx = fb[2]
        yaw = _i16(fb, 3)
        pitch = _i16(fb, 5)
        roll = _i16(fb, 7)
        ang, acc, last = self.angle_rad, self.accel_mps2, self._last
        ang[0] = roll * RVC_RAD_PER_LSB
        ang[1] = pitch * RVC_RAD_PER_LSB
        ang[2] = yaw * RVC_RAD_PER_LSB
        acc[0] = _i16(fb, 9) * RVC_MPS2_PER_LSB
        acc[1] = _i16(fb, 11) * RVC_MPS2_PER_LSB
        acc[2] = _i16(fb, 13) * RVC_MPS2_PER_LSB
        res = self.reserved
        res[0] = fb[15]
        res[1] = fb[16]
        res[2] = fb[17]
        self.index = idx
        if self._primed:
            d = (idx - last[0]) & 0xFF
            if d:
                self.lost_samples += d - 1
            if 0 < d <= self.max_gap_samples:
                k = RVC_RAD_PER_LSB / (d * self.period_s)
                r = self.rate_rps
                r[0] = _wrap_cdeg(roll - last[1]) * k
                r[1] = (pitch - last[2]) * k
                r[2] = _wrap_cdeg(yaw - last[3]) * k
                self.rate_valid = True
            else:
                self.reprimes += 1  # repeated index or a long gap: no rate across it
                self.rate_valid = False
        else:
            self._primed = True
            self.rate_valid = False
        last[0] = idx
        last[1] = roll
        last[2] = pitch
        last[3] = yaw
        self.samples += 1
        return 1


# --- mounting --------------------------------------------------------------------------------------
_AXIS = {"x": X, "y": Y, "z": Z}


@dataclass(frozen=True)
class Mounting:
    """Where each body axis lies in the sensor's frame: a sensor axis (``"x"``, ``"y"``, ``"z"``)
    and a sign (+1 or -1).

    - ``roll``: body x (forward): body roll (unused by the controller, exposed);
    - ``pitch``: body y (left, the axle): body pitch and pitch rate;
    - ``yaw``: body z (up): yaw angle (relative) and yaw rate.

    A body quantity is ``sign * sensor value about that axis``: the Euler angle about it and the
    rate about it (the gyro, or the RVC's differenced angle). The map must be a rotation (each
    sensor axis once, determinant +1): a mirror is no mounting. The default is a sensor mounted x
    forward, y left, z up.

    Only a sensor with its z up (``yaw=("z", 1)``: the default, or turned about z in 90 deg
    steps) is accepted: both sensors give Z-Y-X Euler angles whose first rotation is about the
    vertical, so for a sensor lying on its side or upside down the body's pitch is no single
    sensor angle (only the gyro's axes would still permute). Such a mounting needs the sensor's
    own remapping first (WitMotion's installation direction, the BNO08x's system orientation
    record [BNO080DS] 4); neither is implemented here. Turned 90 or 270 deg, the body's pitch is
    the sensor's roll (its last Euler rotation) and the body's roll its pitch (the middle one):
    exact while either is zero, off by second-order terms when the body both pitches and rolls.
    """

    roll: tuple = ("x", 1)
    pitch: tuple = ("y", 1)
    yaw: tuple = ("z", 1)

    def __post_init__(self) -> None:
        if self.yaw != ("z", 1):
            raise ValueError(
                f"Mounting.yaw must be ('z', 1), a sensor with its z up (the Euler angles start about the "
                f"vertical; remap other mountings in the sensor), got {self.yaw!r}"
            )
        axes = []
        det = 1
        for name in ("roll", "pitch", "yaw"):
            v = getattr(self, name)
            if not (isinstance(v, tuple) and len(v) == 2 and v[0] in _AXIS and v[1] in (1, -1)):
                raise ValueError(f"Mounting.{name} must be (axis in 'x','y','z', sign +1 or -1), got {v!r}")
            axes.append(_AXIS[v[0]])
            det *= v[1]
        if sorted(axes) != [X, Y, Z]:
            named = ", ".join(v[0] for v in (self.roll, self.pitch, self.yaw))
            raise ValueError(f"Mounting must use each sensor axis once; roll, pitch, yaw name {named}")
        inversions = sum(1 for i in range(3) for j in range(i + 1, 3) if axes[i] > axes[j])
        if det * (-1 if inversions % 2 else 1) != 1:
            raise ValueError(f"Mounting {self} is a mirror image (determinant -1), not a rotation: flip one sign")

    def resolved(self) -> tuple:
        """``(roll_axis, roll_sign, pitch_axis, pitch_sign, yaw_axis, yaw_sign)``, axes as X/Y/Z, signs as float."""
        return (
            _AXIS[self.roll[0]],
            float(self.roll[1]),
            _AXIS[self.pitch[0]],
            float(self.pitch[1]),
            _AXIS[self.yaw[0]],
            float(self.yaw[1]),
        )


def parse_mounting(text: str) -> Mounting:
    """``--imu-mount``: the sensor axis and sign of body roll and pitch, e.g. ``"x+,y+"`` (the
    default: sensor x forward, y left) or ``"y+,x-"`` (turned 90 deg about z: sensor y forward);
    yaw is sensor z up (see :class:`Mounting`)."""
    parts = [p.strip().lower() for p in str(text).split(",")]
    if len(parts) != 2 or not all(len(p) == 2 and p[0] in _AXIS and p[1] in "+-" for p in parts):
        raise ValueError(
            f"--imu-mount: two sensor axes with signs for body roll and pitch, e.g. x+,y+ or y+,x-; got {text!r}"
        )
    (ra, rs), (pa, ps) = ((p[0], 1 if p[1] == "+" else -1) for p in parts)
    return Mounting(roll=(ra, rs), pitch=(pa, ps), yaw=("z", 1))


# --- profiles --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Profile:
    """One sensor family: its parser, default baud rate and mounting, nominal output rate."""

    name: str
    parser: type  # the parser class
    default_baud: int  # baud rate out of the box [bit/s]
    default_mounting: Mounting
    nominal_rate_hz: float  # output rate out of the box [Hz]
    #: the output rate a robot file that does not say is taken to have configured [Hz]
    #: (docs/devices/serial-imu.md; hal.imus.ImuProfile)
    default_rate_hz: float | None = None
    serial: bool = True  # hal.imus.ImuProfile: read from a serial port


#: WitMotion: right-handed axes, roll about x, pitch about y, yaw about z, Z-Y-X order [WT901] 5.1.4
#: (its coordinate-system note). A sensor mounted x forward, y left, z up reads the body's pitch
#: about its y axis: pitch = +sensor pitch (positive = top forward, a right-hand rotation about +y;
#: the documents show the axes, never say "counter-clockwise": assumed right-hand like its gyro).
#: 9600 baud and 10 Hz out of the box [WT901MAN] 2.4.2: too slow to balance on; set 115200 baud and
#: 200 Hz with the vendor's tool first.
WITMOTION = Profile("witmotion", WitMotionParser, 9600, Mounting(), 10.0, 200.0)
#: BNO08x RVC: "A positive value is reported for counter-clockwise rotations" [BNO080DS] 4;
#: yaw about Z, pitch about Y, roll about X [BNO080DS] 1.3.5.2. Mounted x forward, y left, z up,
#: pitch = +sensor pitch (counter-clockwise about +y seen from +y = top forward).
BNO08X_RVC = Profile("bno08x-rvc", BnoRvcParser, RVC_BAUD, Mounting(), 1.0 / RVC_PERIOD_S, 100.0)
PROFILES = {p.name: p for p in (WITMOTION, BNO08X_RVC)}


class SerialImu:
    """A serial IMU with :class:`hal.devices.Imu`'s outputs: pitch from the gravity vertical (rad),
    pitch and yaw rates (rad/s), body frame.

    ``profile``: a :class:`Profile` or its name (``"witmotion"``, ``"bno08x-rvc"``); ``port``: a
    device path, opened with ``serial.Serial(port, baudrate, timeout=0)`` (8N1, non-blocking), or
    an object with pyserial's ``in_waiting``, ``readinto`` and ``close``; ``baud``: None for the
    profile's default; ``mounting``: None for the profile's default; ``silence_timeout_s``: how long
    without a good sample :meth:`silent` waits (and a half frame waits before it counts as torn).

    :meth:`poll` reads what is waiting and never blocks; the newest complete sample of that read,
    mapped to the body frame and within ``max_pitch_rad`` / ``max_rate_rps``, becomes the output.
    A sample out of that range counts in ``out_of_range`` and changes nothing; so does an RVC sample
    without a derived rate (the first one and the one after a gap).
    """

    __slots__ = (
        "profile",
        "port",
        "parser",
        "mounting",
        "silence_timeout_s",
        "max_pitch",
        "max_rate",
        "pitch_rad",
        "pitch_rate_rps",
        "yaw_rate_rps",
        "roll_rad",
        "yaw_rad",
        "updates",
        "rejected",
        "out_of_range",
        "superseded",
        "bytes_read",
        "last_sample_s",
        "last_byte_s",
        "_map",
        "_buf",
        "_mv",
        "checker",
        "stale",
        "status",
    )

    def __init__(
        self,
        profile,
        port,
        baud: int | None = None,
        mounting: Mounting | None = None,
        silence_timeout_s: float = 0.05,
        *,
        max_pitch_rad: float = 1.5,
        max_rate_rps: float = 8.0,
        read_size: int = 4096,
    ) -> None:
        if isinstance(profile, str):
            if profile not in PROFILES:
                raise ValueError(f"unknown serial IMU profile {profile!r}; known: {sorted(PROFILES)}")
            profile = PROFILES[profile]
        if not silence_timeout_s > 0.0:
            raise ValueError(f"silence_timeout_s must be > 0 s, got {silence_timeout_s}")
        self.profile = profile
        self.mounting = mounting if mounting is not None else profile.default_mounting
        self._map = self.mounting.resolved()
        self.parser = profile.parser()
        self.silence_timeout_s = silence_timeout_s
        self.max_pitch = max_pitch_rad
        self.max_rate = max_rate_rps
        self._buf = bytearray(read_size)
        self._mv = memoryview(self._buf)
        self.pitch_rad = self.pitch_rate_rps = self.yaw_rate_rps = self.roll_rad = self.yaw_rad = 0.0
        self.updates = 0
        self.rejected = 0
        self.out_of_range = 0
        self.superseded = 0  # complete samples read in the same poll as a newer one (not used)
        # what the firmware's status reads from every IMU (hal.devices.Imu): no E2E, no tick tag
        self.checker = NoE2E()
        self.stale = 0
        self.status = _IMU_OK
        self.bytes_read = 0
        self.last_sample_s = -math.inf  # when the last good sample arrived (poll's now_s)
        self.last_byte_s = -math.inf
        if isinstance(port, str):
            self.port = serial.Serial(port, baudrate=baud or profile.default_baud, timeout=0)
        else:
            self.port = port

    def poll(self, now_s: float) -> bool:
        """Read what is waiting (never blocks) and parse it; True if a new good sample came in."""
        port, p = self.port, self.parser
        waiting = port.in_waiting
        if not waiting:
            if p.n and now_s - self.last_byte_s > self.silence_timeout_s:
                p.drop_partial()
                self.rejected = p.checksum_errors
            return False
        got = port.readinto(self._mv if waiting >= len(self._buf) else self._mv[:waiting])
        if not got:
            return False
        self.bytes_read += got
        self.last_byte_s = now_s
        k = p.feed(self._buf, got)
        self.rejected = p.checksum_errors
        if not k:
            return False
        self.superseded += k - 1
        if not p.rate_valid:
            return False
        ra, rs, pa, ps, ya, ys = self._map
        ang, rate = p.angle_rad, p.rate_rps
        pitch = ps * ang[pa]
        pitch_rate = ps * rate[pa]
        yaw_rate = ys * rate[ya]
        mp, mr = self.max_pitch, self.max_rate
        if not (-mp <= pitch <= mp and -mr <= pitch_rate <= mr and -mr <= yaw_rate <= mr):
            self.out_of_range += 1  # beyond the plausible range: not used
            return False
        self.pitch_rad = pitch
        self.pitch_rate_rps = pitch_rate
        self.yaw_rate_rps = yaw_rate
        self.roll_rad = rs * ang[ra]
        self.yaw_rad = ys * ang[ya]
        self.last_sample_s = now_s
        self.updates += 1
        return True

    def reset(self) -> None:
        """The firmware's device reset: the outputs stay what the last sample said."""
        return None

    def silent(self, now_s: float) -> bool:
        """No good sample within ``silence_timeout_s`` before ``now_s`` (True before the first)."""
        return now_s - self.last_sample_s > self.silence_timeout_s

    def close(self) -> None:
        self.port.close()
