"""twip host's gamepad input with a virtual pad made with uinput (tools/host/gamepad.py).

Needs /dev/uinput (the kernel's uinput module) and the right to write it: this machine's kernel
has no uinput, so these run where ``make test-vcan`` runs (its VM boots Debian's stock kernel,
which has the module: ``python -m tools.vcan_tests tests/test_host_gamepad.py -s``). They are
marked ``socketcan`` for that reason: the quick tier leaves them out, make test-vcan runs them and
fails on a skip. The timing figures are printed (-s), never asserted.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import time
import uuid

import can
import pytest

evdev = pytest.importorskip("evdev")

from evdev import AbsInfo, UInput, ecodes  # noqa: E402

from hal.codec import CodecSet  # noqa: E402
from hal.dbc import default_database  # noqa: E402
from tools.host.gamepad import GamepadInput, MappingError, choose, find_pads  # noqa: E402
from tools.host.logic import HostLimits, HostLogic  # noqa: E402
from tools.host.node import HostNode  # noqa: E402

pytestmark = [pytest.mark.socketcan]

DRIVE = CodecSet(default_database())["DriveCmd"]
BUTTONS = ("BTN_TL", "BTN_EAST", "BTN_START", "BTN_SOUTH", "BTN_SELECT", "BTN_WEST", "BTN_NORTH")


def _uinput_ok() -> tuple[bool, str]:
    if not os.path.exists("/dev/uinput"):
        subprocess.run(["modprobe", "uinput"], capture_output=True)
    if not os.path.exists("/dev/uinput"):
        return False, "no /dev/uinput (this kernel has no uinput module: run it where make test-vcan runs)"
    if not os.access("/dev/uinput", os.W_OK):
        return False, "/dev/uinput is not writable by this user"
    return True, ""


OK, WHY = _uinput_ok()
pytestmark.append(pytest.mark.skipif(not OK, reason=WHY))


def _pad(axes=("ABS_Y", "ABS_RX"), name="Microsoft X-Box 360 pad (twip test)"):
    info = AbsInfo(value=0, min=-32768, max=32767, fuzz=16, flat=128, resolution=0)
    caps = {
        ecodes.EV_KEY: [ecodes.ecodes[b] for b in BUTTONS],
        ecodes.EV_ABS: [(ecodes.ecodes[a], info) for a in axes],
    }
    ui = UInput(caps, name=f"{name} {uuid.uuid4().hex[:6]}", vendor=0x045E, product=0x028E)
    time.sleep(0.5)  # udev creates the event node
    return ui


def _device_of(ui):
    for d in find_pads():
        if d.name == ui.name:
            return d
    raise AssertionError(f"the virtual pad {ui.name!r} is not in /dev/input")


def _press(ui, button: str, value: int = 1) -> None:
    ui.write(ecodes.EV_KEY, ecodes.ecodes[button], value)
    ui.syn()


def _click(ui, button: str) -> None:
    _press(ui, button, 1)
    _press(ui, button, 0)


def _stick(ui, axis: str, value: int) -> None:
    ui.write(ecodes.EV_ABS, ecodes.ecodes[axis], value)
    ui.syn()


def _wait_drive(rx, pred, timeout_s: float = 2.0):
    """The first DriveCmd for which ``pred`` holds: (its send time, time.time() s, the virtual
    bus's stamp: this receiver's own wake-up latency is not the host's), its fields."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = rx.recv(0.05)
        if m is not None and m.arbitration_id == DRIVE.frame_id:
            d = tuple(DRIVE.decode(m.data))
            if pred(d):
                return m.timestamp, d
    return None, None


def _rig(ui):
    ch = f"twip-pad-{uuid.uuid4().hex}"
    tx, rx = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    node = HostNode(tx, HostLogic(HostLimits()))
    pad, mapping = choose([_device_of(ui)], None, None)
    assert mapping.name == "Xbox-style"  # matched by the pad's name
    gp = GamepadInput(node, pad, mapping, 2.0, 2.0)
    import threading

    threading.Thread(target=gp.run, daemon=True).start()
    node.start()
    return node, gp, tx, rx


def _enable(ui, rx) -> None:
    _click(ui, "BTN_START")
    _click(ui, "BTN_SOUTH")
    t, d = _wait_drive(rx, lambda d: d[3] == 1)
    assert t is not None, "no Enable 1 after Start + A"


def test_GIVEN_a_virtual_pad_THEN_the_estop_button_latches_at_once_20_times():
    ui = _pad()
    node, gp, tx, rx = _rig(ui)
    lat_ms = []
    try:
        _enable(ui, rx)
        for _ in range(20):
            while rx.recv(0) is not None:  # drain
                pass
            t0 = time.time()
            _press(ui, "BTN_EAST", 1)
            t1, d = _wait_drive(rx, lambda d: d[4] == 1)
            _press(ui, "BTN_EAST", 0)
            assert t1 is not None and d[3] == 0 and d[5] == 0.0
            lat_ms.append((t1 - t0) * 1e3)
            _click(ui, "BTN_SELECT")  # release the E-stop: Back, then A
            _click(ui, "BTN_SOUTH")
            assert _wait_drive(rx, lambda d: d[4] == 0)[0] is not None
            _enable(ui, rx)
    finally:
        gp.quit.set()
        node.stop()
        ui.close()
        tx.shutdown()
        rx.shutdown()
    print(
        f"\ngamepad E-stop: button event -> DriveCmd EStop 1 over {len(lat_ms)} presses: median "
        f"{statistics.median(lat_ms):.2f} ms ({statistics.median(lat_ms) / 2:.2f} ticks of 2 ms), max "
        f"{max(lat_ms):.2f} ms ({max(lat_ms) / 2:.2f} ticks)"
    )


def test_GIVEN_driving_with_the_deadman_WHEN_the_pad_is_unplugged_THEN_the_references_ramp_to_zero():
    ui = _pad()
    node, gp, tx, rx = _rig(ui)
    try:
        _enable(ui, rx)
        _press(ui, "BTN_TL", 1)  # the dead-man held
        _stick(ui, "ABS_Y", -32768)  # full forward (up is negative)
        t, d = _wait_drive(rx, lambda d: d[5] >= 1.99, 5.0)
        assert t is not None, "never reached 2 m/s"
        t_unplug = time.time()
        ui.close()  # the uinput device destroyed: the pad unplugged
        t0, d0 = _wait_drive(rx, lambda d: d[5] == 0.0, 5.0)
        assert t0 is not None and d0[3] == 1  # zero, still enabled: the robot keeps balancing
        assert gp.closed.is_set()
    finally:
        gp.quit.set()
        node.stop()
        tx.shutdown()
        rx.shutdown()
    bound = node.logic.limits.loss_bound_s()
    late = node.cycle_late_max_s
    print(
        f"\ngamepad unplugged at 2 m/s: references zero after {t0 - t_unplug:.3f} s (stated bound "
        f"{bound:.2f} s from the last input, for cycles on time; the latest cycle was {late * 1e3:.1f} ms late)"
    )


def test_GIVEN_a_pad_without_the_mapped_axis_THEN_one_clear_line():
    ui = _pad(axes=("ABS_Y",))
    try:
        with pytest.raises(MappingError, match="has no axis ABS_RX for turn"):
            choose([_device_of(ui)], "xbox", None)
    finally:
        ui.close()
