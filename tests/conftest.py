"""Fixtures shared by the test modules."""

import time

import pytest

from hal.bus import open_buses


@pytest.fixture(autouse=True)
def no_leaked_buses():
    """Fail a test that leaves a bus opened by hal.bus.open_bus() running (and close it)."""
    before = set(map(id, open_buses()))
    yield
    leaked = [b for b in open_buses() if id(b) not in before]
    for b in leaked:
        b.shutdown()
    assert not leaked, f"test leaked open buses: {leaked}"


def scenario_of(spec: str):
    """A scenario by name, or ``NAME:SECONDS`` cut to its first SECONDS: the short form of a claim
    in make test (e.g. ``ramp-climb:12``: the run-up and 5 s of the ramp), the whole one in make
    test-all. The figures it is compared with come from the same cut scenario."""
    from dataclasses import replace

    from sim_bus.scenarios import build

    name, _, seconds = spec.partition(":")
    sc = build(name)
    return replace(sc, duration_s=float(seconds)) if seconds else sc


def run_twip(argv, capsys):
    """Run the ``twip`` command line in-process: (exit code, stdout)."""
    from tools import cli

    rc = cli.main(argv)
    return rc, capsys.readouterr().out


# --- transports ----------------------------------------------------------------------------------
# Cross-process tests run on udp_multicast everywhere and, where the kernel has CAN and vcan0 is
# up, on socketcan too. The socketcan cases carry the ``socketcan`` marker: ``make test-vcan``
# selects them (``-m socketcan``), natively or in a VM with a stock kernel.

from hal.bus import BusConfig, unique_udp_channel, vcan_available  # noqa: E402

VCAN_OK, VCAN_REASON = vcan_available("vcan0")
needs_vcan = pytest.mark.skipif(not VCAN_OK, reason=f"vcan0 not available: {VCAN_REASON}")
SOCKETCAN = pytest.param("socketcan", marks=[pytest.mark.socketcan, needs_vcan], id="socketcan")
#: the same, for the tests that run whole scenarios several times (minutes each in the emulated
#: machine of make test-vcan; its CI subset, ``-m "socketcan and not long"``, leaves them out)
SOCKETCAN_LONG = pytest.param("socketcan", marks=[pytest.mark.socketcan, pytest.mark.long, needs_vcan], id="socketcan")
TRANSPORTS = ("udp", SOCKETCAN)


@pytest.fixture(params=TRANSPORTS)
def transport(request):
    """``"udp"`` or ``"socketcan"`` (vcan0), as ``run_over_bus(bus=...)`` takes it."""
    return request.param


def bus_config(transport: str) -> BusConfig:
    """A bus for one run: a fresh udp_multicast group and port, or vcan0."""
    return unique_udp_channel() if transport == "udp" else BusConfig("socketcan", "vcan0")


def wait_balancing(cfg, min_ticks: int, timeout_s: float = 600.0, procs=()) -> None:
    """Until a FwStatus frame on the bus says BALANCING at tick ``min_ticks`` or later; fails at
    once when one of ``procs`` (Popen) has ended."""
    from hal.bus import open_bus
    from hal.dbc import load_database
    from hal.protocol import FwState

    st = load_database().get_message_by_name("FwStatus")
    with open_bus(cfg) as bus:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            for p in procs:  # tools.procs.Proc
                if not p.running():
                    pytest.fail(f"{p.name} ended (exit code {p.returncode}) before balancing")
            m = bus.recv(1.0)
            if m is not None and m.arbitration_id == st.frame_id:
                d = st.decode(m.data, decode_choices=False)
                if d["FwStatus_State"] == FwState.BALANCING and d["FwStatus_Tick"] >= min_ticks:
                    return
                if d["FwStatus_State"] == FwState.FAULT:  # FAULT is latched: it will never balance, say so now
                    fault = st.decode(m.data)["FwStatus_Fault"]
                    pytest.fail(
                        f"the firmware went to FAULT ({fault}) at tick {d['FwStatus_Tick']} before balancing "
                        f"{min_ticks} ticks (missed feedback {d['FwStatus_MissedFb']}, "
                        f"overruns {d['FwStatus_Overruns']})"
                    )
    pytest.fail(f"the firmware did not balance {min_ticks} ticks within {timeout_s:g} s")
