"""twip tune against twip-fw and twip-sim in lockstep over udp_multicast (tools/dev/tune_demo.py's
rig): the firmware's answers to twip tune while the robot balances, a bad CRC and a replayed
counter sent raw, and save then a restart of the firmware from the saved file. twip tune runs in
this process (its start-up is the only difference from the command: tools/dev/tune_demo.py runs it
as one)."""

from __future__ import annotations

import difflib
import time

import pytest

from hal.protocol_enums import ParamOp, ParamResult

pytestmark = [pytest.mark.bus]


def _tune(capsys, rig, *argv, config=None) -> tuple[int, str, str]:
    from tools.cli import main

    rc = main(["tune", "--config", str(config or rig.config), *rig.bus, *argv])
    out = capsys.readouterr()
    return rc, out.out.strip(), out.err.strip()


def test_twip_tune_against_the_firmware_in_lockstep_refusals_save_and_restart(tmp_path, capsys):
    from tools.dev.tune_demo import Raw, Rig

    t0 = time.monotonic()
    with Rig(tmp_path) as rig:
        t_up = time.monotonic() - t0
        assert _tune(capsys, rig, "set", "kp_vel_nms_per_m", "8") == (0, "kp_vel_nms_per_m = 8 N m s/m APPLIED", "")
        rc, out, _ = _tune(capsys, rig, "set", "kp_vel_nms_per_m", "2000")
        assert (rc, out) == (1, "kp_vel_nms_per_m = 8 N m s/m OUT_OF_RANGE (asked 2000: range 0..1000 N m s/m)")
        rc, out, _ = _tune(capsys, rig, "set", "max_missed_ticks", "8")  # the simulator's host has it balancing
        assert rc == 1 and out.startswith("max_missed_ticks = 5 ticks NOT_ALLOWED_IN_STATE"), out
        rc, out, _ = _tune(capsys, rig, "set", "kp_vel_nms_per_m", "20")
        assert rc == 1 and "STEP_TOO_LARGE (asked 20: while balancing one change is at most 2 N m s/m)" in out, out
        raw = Raw(rig)
        try:
            raw.request(ParamOp.GET, 0)  # this requester's handshake
            raw.request(ParamOp.GET, 0)
            seq = raw.tx.seq
            bad = bytearray(raw.tx.encode(ParamOp.SET, 0, 9.0).data)
            bad[0] ^= 0xFF
            crc = raw.send(bytes(bad), seq)
            raw.request(ParamOp.GET, 0)
            seq = raw.tx.seq
            frame = bytes(raw.tx.encode(ParamOp.SET, 0, 8.5).data)
            first, again = raw.send(frame, seq), raw.send(frame, seq)
        finally:
            raw.close()
        assert crc.result == ParamResult.E2E_REJECTED and crc.value == 8.0  # not applied: the value in force
        assert first.result == ParamResult.APPLIED and again.result == ParamResult.E2E_REJECTED
        saved = tmp_path / "tuned.toml"
        assert _tune(capsys, rig, "set", "accel_limit_mps2", "0.9")[0] == 0
        rc, out, err = _tune(capsys, rig, "save", str(saved))
        assert rc == 0 and out.endswith("2 values written"), (out, err)
        t1 = time.monotonic()
        rig.restart(saved)
        t_restart = time.monotonic() - t1
        got = [_tune(capsys, rig, "get", n, config=saved)[1] for n in ("kp_vel_nms_per_m", "accel_limit_mps2")]
    print(f"rig up {t_up:.1f} s, restart {t_restart:.1f} s, all {time.monotonic() - t0:.1f} s")
    assert got == ["kp_vel_nms_per_m = 8.5 N m s/m OK", "accel_limit_mps2 = 0.9 m/s^2 OK"]
    diff = [
        ln
        for ln in difflib.unified_diff(rig.config.read_text().splitlines(), saved.read_text().splitlines(), n=0)
        if ln[:1] in "+-" and ln[:3] not in ("---", "+++")
    ]
    assert diff == ["-kp_vel_nms_per_m = 7.2502", "+kp_vel_nms_per_m = 8.5", "+accel_limit_mps2 = 0.9"]
