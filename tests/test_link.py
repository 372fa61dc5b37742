"""The SocketCAN link as the kernel and python-can report it (hal/link.py): ``ip link`` parsed in
both its forms, the controller's state and counters judged before and after a window, error frames
and python-can's bus state in words. ``twip doctor``'s use of them is tests/test_doctor.py's."""

from __future__ import annotations

import json

import can
import pytest

from hal import link as L


class _StateBus:
    def __init__(self, state=None) -> None:
        self._state = state

    @property
    def state(self):
        if self._state is None:
            raise NotImplementedError
        return self._state


@pytest.mark.parametrize(
    "state, word",
    [
        (can.BusState.ERROR, "ERROR (bus-off)"),
        (can.BusState.PASSIVE, "PASSIVE (error passive)"),
        (can.BusState.ACTIVE, None),
    ],
)
def test_python_cans_bus_state_in_words(state, word):
    text, problems = L.bus_state_problems(_StateBus(state))
    assert text == state.name
    if word is None:
        assert problems == []
    else:
        assert len(problems) == 1 and word in problems[0]


def test_an_interface_that_cannot_tell_its_state_is_no_problem():
    assert L.bus_state_problems(_StateBus()) == ("unknown (NotImplementedError)", [])


def test_error_frames_in_words():
    assert L.error_frame_text(0x104, bytes([0, 0x40])) == "CRTL+RESTARTED(ACTIVE)"
    assert L.error_frame_text(0x040, bytes(8)) == "BUSOFF"
    assert L.error_frame_text(0x004, bytes([0, 0x20])) == "CRTL(TX_PASSIVE)"


# canned ``ip -json -details -statistics link show can0`` (iproute2 >= 5.x layout, ip/iplink_can.c)
def _ip_json(state="ERROR-ACTIVE", restarts=0, bus_off=0, up=True):
    return json.dumps(
        [
            {
                "ifname": "can0",
                "flags": ["NOARP", "UP", "LOWER_UP", "ECHO"] if up else ["NOARP", "ECHO"],
                "operstate": "UP" if up else "DOWN",
                "linkinfo": {
                    "info_kind": "can",
                    "info_data": {"state": state, "berr_counter": {"tx": 0, "rx": 0}, "restart_ms": 100},
                    "info_xstats": {
                        "restarts": restarts,
                        "bus_error": 0,
                        "arbitration_lost": 0,
                        "error_warning": 0,
                        "error_passive": 0,
                        "bus_off": bus_off,
                    },
                },
                "stats64": {"rx": {"errors": 0, "dropped": 0}, "tx": {"errors": 0, "dropped": 0}},
            }
        ]
    )


IP_TEXT = """3: can0: <NOARP,UP,LOWER_UP,ECHO> mtu 16 qdisc pfifo_fast state UP mode DEFAULT group default qlen 10
    link/can  promiscuity 0 minmtu 0 maxmtu 0
    can state BUS-OFF (berr-counter tx 248 rx 0) restart-ms 100
\t  bitrate 1000000 sample-point 0.750
\t  re-started bus-errors arbit-lost error-warn error-pass bus-off
\t  2          0          0          1          1          2
"""


def test_the_kernels_view_of_a_socketcan_controller():
    ok = L.parse_ip_link(_ip_json())
    assert ok["state"] == "ERROR-ACTIVE" and L.link_report(ok, ok) == ([], ["error counters tx 0 rx 0"])
    off = L.parse_ip_link(_ip_json("BUS-OFF", restarts=3, bus_off=3))
    problems, _ = L.link_report(ok, off)
    assert "bus in error: the controller is BUS-OFF" in problems
    assert (
        "bus in error: 3 restarts during the window" in problems
        and "bus in error: 3 bus-off events during the window" in problems
    )
    passive = L.parse_ip_link(_ip_json("ERROR-PASSIVE"))
    assert L.link_report(ok, passive)[0] == ["bus in error: the controller is ERROR-PASSIVE"]
    down = L.parse_ip_link(_ip_json(up=False))
    assert any("down" in p for p in L.link_report(ok, down)[0])
    # an iproute2 whose JSON lacks the CAN state: the text form
    txt = L.parse_ip_link(IP_TEXT)
    assert txt["state"] == "BUS-OFF" and txt["berr"] == {"tx": 248, "rx": 0} and txt["xstats"]["restarts"] == 2
    assert "bus in error: the controller is BUS-OFF" in L.link_report(None, txt)[0]
