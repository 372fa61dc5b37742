"""hal.busload: frames and bits per second from the DBC and the rates; load, max rate, budget check;
``twip busload``. The expected numbers are computed here from the frame rules and the bit formula,
never typed in (except the classic 135 / 111 bits of an 8-byte frame)."""

from __future__ import annotations

import json

import pytest
from conftest import run_twip

from hal import busload as BL
from hal.dbc import load_database

PER_TICK = ("Sync", "MotorCmd_R", "MotorCmd_L", "MotorFb_R", "MotorFb_L", "ImuMotion")
DRIVE_HZ = 50.0  # DriveCmd at its DBC cycle time, 20 ms, whatever the control rate
EVERY_5 = ("ImuAccel", "MotorStatus_R", "MotorStatus_L")
STATUS = ("FwStatus", "FwTiming", "FwCounters", "TelemRef", "TelemDist", "TelemTorque")
TRUTH = ("TruthPose", "TruthVel", "TruthTerrain", "TruthTorque", "TruthDist")
#: the firmware's frames at their DBC cycle time whatever the rate (FwParams: 100 ms)
DBC_CYCLIC = {"FwParams": 10.0}
HEARTBEATS = ("Heartbeat_FW", "Heartbeat_DRV_R", "Heartbeat_DRV_L", "Heartbeat_IMU", "Heartbeat_HOST")


def worst_bits(n: int) -> int:
    return 47 + 8 * n + (34 + 8 * n - 1) // 4


def expected_frames_per_s(rate: float, status_every: int = 5, sim: bool = False) -> float:
    per_tick = len(PER_TICK) + len(EVERY_5) / 5 + len(STATUS) / status_every + (len(TRUTH) + 1 if sim else 0)
    return (
        per_tick * rate
        + (0.0 if sim else DRIVE_HZ)
        + 10.0 * (len(HEARTBEATS) + (1 if sim else 0))
        + sum(DBC_CYCLIC.values())
    )


# --- bits per frame ---------------------------------------------------------------------------------


def test_frame_bits_formula():
    assert BL.frame_bits(8) == 135 == worst_bits(8)
    assert BL.frame_bits(8, stuffing="none") == 111
    for n in range(9):
        assert BL.frame_bits(n) == worst_bits(n)
        assert BL.frame_bits(n, stuffing="none") == 47 + 8 * n
        assert BL.frame_bits(n, extended=True) == 67 + 8 * n + (54 + 8 * n - 1) // 4
    with pytest.raises(ValueError):
        BL.frame_bits(9)
    with pytest.raises(ValueError):
        BL.frame_bits(8, stuffing="average")


def test_docstring_states_the_formula():
    assert "135" in BL.__doc__ and "47 + 8n + floor((34 + 8n - 1) / 4)" in BL.__doc__


# --- frames per message -------------------------------------------------------------------------------


@pytest.mark.parametrize("rate", [100.0, 500.0, 1000.0])
@pytest.mark.parametrize("status_every", [1, 5, 10])
def test_frames_per_message(rate, status_every):
    r = BL.bus_load(rate, 1_000_000, status_every=status_every)
    f = {m["name"]: m["frames_per_s"] for m in r["messages"]}
    for n in PER_TICK:
        assert f[n] == pytest.approx(rate)
    for n in EVERY_5:
        assert f[n] == pytest.approx(rate / 5)
    for n in STATUS:
        assert f[n] == pytest.approx(rate / status_every)
    for n in HEARTBEATS:
        assert f[n] == pytest.approx(10.0)
    assert f["DriveCmd"] == pytest.approx(DRIVE_HZ)
    for n, hz in DBC_CYCLIC.items():
        assert f[n] == pytest.approx(hz)
    for n in TRUTH + ("Heartbeat_SIM",):
        assert n not in f  # only on a simulator bus
    assert r["frames_per_s"] == pytest.approx(expected_frames_per_s(rate, status_every))
    assert set(f) == set(PER_TICK + EVERY_5 + STATUS + HEARTBEATS + ("DriveCmd", *DBC_CYCLIC))


def test_sim_frames_only_with_include_sim():
    r = BL.bus_load(500.0, 1_000_000, include_sim=True)
    f = {m["name"]: m["frames_per_s"] for m in r["messages"]}
    for n in TRUTH:
        assert f[n] == pytest.approx(500.0)
        assert 0x600 <= next(m["frame_id"] for m in r["messages"] if m["name"] == n) <= 0x604
    assert f["Heartbeat_SIM"] == pytest.approx(10.0)
    assert r["frames_per_s"] == pytest.approx(expected_frames_per_s(500.0, sim=True))


def test_bits_and_load_sum_up():
    db = load_database()
    for sim in (False, True):
        for br in BL.BITRATES:
            r = BL.bus_load(500.0, br, include_sim=sim, db=db)
            assert all(m["bits_per_frame"] == worst_bits(m["dlc"]) for m in r["messages"])
            assert all(m["bits_per_frame_nominal"] == 47 + 8 * m["dlc"] for m in r["messages"])
            bits = sum(m["frames_per_s"] * worst_bits(m["dlc"]) for m in r["messages"])
            assert r["bits_per_s"] == pytest.approx(bits)
            assert r["load"] == pytest.approx(bits / br) == pytest.approx(r["load_worst"])
            assert r["load_nominal"] == pytest.approx(
                sum(m["frames_per_s"] * (47 + 8 * m["dlc"]) for m in r["messages"]) / br
            )
            # every frame of this DBC is 8 bytes: load = frames/s * 135 / bit rate
            assert r["load"] == pytest.approx(expected_frames_per_s(500.0, sim=sim) * 135 / br)


def test_unknown_message_counts_at_its_dbc_cycle_time():
    import cantools

    db = load_database()
    extra = cantools.database.can.Message(frame_id=0x333, name="Extra", length=8, signals=[], cycle_time=50)
    db.messages.append(extra)
    r = BL.bus_load(500.0, 1_000_000, db=db)
    row = next(m for m in r["messages"] if m["name"] == "Extra")
    assert row["rule"] == "dbc" and row["frames_per_s"] == pytest.approx(20.0)


# --- max rate and the budget ---------------------------------------------------------------------------


@pytest.mark.parametrize("sim", [False, True])
@pytest.mark.parametrize("limit", [0.5, 0.6, 0.7])
@pytest.mark.parametrize("bitrate", BL.BITRATES)
def test_max_rate_is_where_the_load_meets_the_limit(sim, limit, bitrate):
    m = BL.max_rate(bitrate, limit, include_sim=sim)
    # independent of the rate
    hb = 10.0 * (len(HEARTBEATS) + (1 if sim else 0)) + (0.0 if sim else DRIVE_HZ) + sum(DBC_CYCLIC.values())
    per_tick = expected_frames_per_s(1.0, sim=sim) - hb
    assert m == pytest.approx(max(0.0, (limit * bitrate / 135 - hb) / per_tick))
    if m > 1.0:
        assert BL.bus_load(m, bitrate, include_sim=sim)["load"] == pytest.approx(limit)
        assert BL.bus_load(m * 1.001, bitrate, include_sim=sim)["load"] > limit
        assert BL.bus_load(m * 0.999, bitrate, include_sim=sim)["load"] < limit
        BL.check_budget(m * 0.999, bitrate, limit, include_sim=sim)
        with pytest.raises(BL.BusBudgetError):
            BL.check_budget(m * 1.001, bitrate, limit, include_sim=sim)


def test_default_configuration_against_the_60_percent_limit():
    """500 Hz, status every 5, no simulator frames, 1 Mbit/s: whatever the arithmetic says."""
    load = expected_frames_per_s(500.0) * 135 / 1e6
    fits = load <= 0.6
    assert BL.bus_load(500.0, 1_000_000)["load"] == pytest.approx(load)
    assert (500.0 <= BL.max_rate(1_000_000, 0.6)) == fits
    if fits:
        BL.check_budget(500.0, 1_000_000, 0.6)
    else:
        with pytest.raises(BL.BusBudgetError):
            BL.check_budget(500.0, 1_000_000, 0.6)
    # without stuffing the same configuration is far below the limit
    assert BL.bus_load(500.0, 1_000_000, stuffing="none")["load"] == pytest.approx(
        expected_frames_per_s(500.0) * 111 / 1e6
    )


def test_1khz_with_simulator_frames_does_not_fit_1mbit():
    load = expected_frames_per_s(1000.0, sim=True) * 135 / 1e6
    assert load > 0.6
    with pytest.raises(BL.BusBudgetError) as ei:
        BL.check_budget(1000.0, 1_000_000, 0.6, include_sim=True)
    e = ei.value
    assert e.rate_hz == 1000.0 and e.limit == 0.6 and e.load == pytest.approx(load)
    msg = str(e)
    assert "1000 Hz" in msg and f"{100 * load:.1f} %" in msg and "60 %" in msg
    assert f"{e.max_rate_hz:.1f} Hz" in msg
    assert isinstance(e, ValueError)


def test_check_budget_passes_and_validates():
    BL.check_budget(100.0, 1_000_000, 0.6)
    for bad in (
        dict(rate_hz=0.0, bitrate=1_000_000),
        dict(rate_hz=500.0, bitrate=0),
        dict(rate_hz=500.0, bitrate=1_000_000, limit=1.5),
    ):
        with pytest.raises(ValueError):
            BL.check_budget(**bad)
    with pytest.raises(ValueError):
        BL.bus_load(500.0, 1_000_000, status_every=0)


# --- twip busload ------------------------------------------------------------------------------------


def twip(argv, capsys):
    return run_twip(argv, capsys)


def test_cli_json(capsys):
    rc, out = twip(["busload", "--json"], capsys)
    assert rc == 0
    d = json.loads(out)
    assert d["rate_hz"] == 500.0 and d["limit"] == 0.6 and d["include_sim"] is False
    assert [b["bitrate"] for b in d["bitrates"]] == list(BL.BITRATES)
    for b in d["bitrates"]:
        assert b["load"] == pytest.approx(d["bits_per_s"] / b["bitrate"])
        assert b["fits"] == (b["load"] <= 0.6)
        assert b["max_rate_hz"] == pytest.approx(BL.max_rate(b["bitrate"], 0.6))
    want = set(PER_TICK + EVERY_5 + STATUS + HEARTBEATS + ("DriveCmd", *DBC_CYCLIC))
    assert {m["name"] for m in d["messages"]} == want
    for m in d["messages"]:
        assert {"name", "frame_id", "frames_per_s", "bits_per_frame", "bits_per_s"} <= set(m)


def test_cli_options_and_table(capsys):
    rc, out = twip(
        ["busload", "--rate", "1000", "--status-every", "10", "--limit", "0.7", "--with-sim", "--json"], capsys
    )
    assert rc == 0
    d = json.loads(out)
    assert d["frames_per_s"] == pytest.approx(expected_frames_per_s(1000.0, 10, sim=True))
    assert d["limit"] == 0.7 and d["status_every"] == 10
    rc, out = twip(["busload"], capsys)
    assert rc == 0
    for word in ("Sync", "Heartbeat_FW", "total", "1000 kbit", "125 kbit", "max rate"):
        assert word in out
    assert "TruthPose" not in out


@pytest.mark.parametrize("argv", [["--rate", "0"], ["--limit", "0"], ["--limit", "2"], ["--status-every", "0"]])
def test_cli_bad_input(argv, capsys):
    rc, _ = twip(["busload", *argv], capsys)
    assert rc == 2
