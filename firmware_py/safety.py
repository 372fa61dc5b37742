"""The safety state machine: named states and events; FAULT is latched until an explicit reset.

BOOT -> WAIT_DEVICES (until the heartbeats of both drivers and the IMU are seen) -> READY
(torque off) -> BALANCING (host enables) ; any fault -> FAULT (zero torque, latched until the
host sends FaultReset with Enable off); e-stop from the host -> ESTOP (zero torque) until the
e-stop is released and the host enables again.

States and fault codes are the DBC's (FwStatus_State, FwStatus_Fault: :mod:`hal.protocol`),
bound here to plain ints once, for the tick's comparisons.
"""

from __future__ import annotations

from hal.protocol import Fault, FwState, fault_text

BOOT, WAIT_DEVICES, READY, BALANCING, FAULT, ESTOP = (
    int(FwState[n]) for n in ("BOOT", "WAIT_DEVICES", "READY", "BALANCING", "FAULT", "ESTOP")
)
STATE_NAMES = {int(s): s.name for s in FwState}

# Fault codes
F_NONE = int(Fault.NONE)
F_TIP_OVER = int(Fault.TIP_OVER)
F_FEEDBACK_TIMEOUT = int(Fault.FEEDBACK_TIMEOUT)
F_IMU_TIMEOUT = int(Fault.IMU_TIMEOUT)
F_EXCEPTION = int(Fault.EXCEPTION)
F_NON_FINITE = int(Fault.NON_FINITE_INPUT)
F_HOST_TIMEOUT = int(Fault.HOST_TIMEOUT)
F_DRIVER_FAULT = int(Fault.DRIVER_FAULT)
F_HEARTBEAT_TIMEOUT = int(Fault.HEARTBEAT_TIMEOUT)
F_IMU_IMPLAUSIBLE = int(Fault.IMU_IMPLAUSIBLE)
F_ENCODER_IMPLAUSIBLE = int(Fault.ENCODER_IMPLAUSIBLE)
F_DRIVER_NO_TORQUE = int(Fault.DRIVER_NO_TORQUE)
F_TX_REFUSED = int(Fault.TX_REFUSED)
F_BAD_CONFIG = int(Fault.BAD_CONFIG)
FAULT_NAMES = {int(f): fault_text(f) for f in Fault}  # code -> "imu timeout" (the status line's text)


class SafetyStateMachine:
    """``enable_edge``: after start-up READY -> BALANCING needs the host's Enable seen 0 first (a
    rising edge): a firmware restarted while the host keeps sending Enable 1 does not re-arm by
    itself (robot file ``[host] enable = "edge"``). Level (default): Enable 1 in READY arms."""

    __slots__ = ("state", "fault", "transitions", "enable_low_seen")

    def __init__(self, enable_edge: bool = False) -> None:
        self.state = BOOT
        self.fault = F_NONE
        self.transitions = 0
        self.enable_low_seen = not enable_edge

    def _go(self, state: int) -> None:
        if state != self.state:
            self.state = state
            self.transitions += 1

    def boot_done(self) -> None:
        if self.state == BOOT:
            self._go(WAIT_DEVICES)

    def devices_seen(self) -> None:
        if self.state == WAIT_DEVICES:
            self._go(READY)

    def trip(self, fault: int) -> None:
        """Any fault: zero torque from now on, latched."""
        if self.state != FAULT:
            self.fault = fault
            self._go(FAULT)

    def host(self, enable: bool, estop: bool, fault_reset: bool) -> None:
        """Apply the host's drive command flags."""
        s = self.state
        if not enable:
            self.enable_low_seen = True
        if estop:
            if s in (READY, BALANCING):
                self._go(ESTOP)
            return
        if s == ESTOP and not enable:
            self._go(READY)
        elif s == FAULT and fault_reset and not enable:
            self.fault = F_NONE
            self._go(READY)
        elif s == READY and enable and self.enable_low_seen:
            self._go(BALANCING)
        elif s == BALANCING and not enable:
            self._go(READY)

    @property
    def torque_allowed(self) -> bool:
        return self.state == BALANCING

    @property
    def name(self) -> str:
        return STATE_NAMES[self.state]
