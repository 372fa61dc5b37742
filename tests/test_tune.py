"""twip tune and its client (tools/tune/): the lines and exit codes, the table-CRC refusal, the retry
of a lost request, save's round trip, and twip live --tune's Foxglove parameters with the token
rule, in process against a stand-in of the firmware's parameter server on a virtual bus (the
rules in short: range, state, restart: tests/tune_fake.py; tests/test_tune_bus.py runs twip tune
against twip-fw and twip-sim in lockstep)."""

from __future__ import annotations

import json
import shutil
import threading
import time
import uuid
from pathlib import Path

import can
import pytest
from tune_fake import REQ, FakeFirmware

from hal.e2e import VALID, E2EProtector
from hal.param_table import PARAMS, TABLE_CRC, by_name
from hal.protocol_enums import ParamOp, ParamResult

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "table2-twip.toml"


@pytest.fixture
def channel():
    return f"twip-tune-{uuid.uuid4().hex}"


@pytest.fixture
def robot(tmp_path):
    p = tmp_path / "robot.toml"
    shutil.copy(EXAMPLE, p)
    return p


def tune(capsys, robot, channel, *argv) -> tuple[int, str, str]:
    from tools.cli import main

    rc = main(["tune", "--config", str(robot), "--interface", "virtual", "--channel", channel, *argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


# -- lines and exit codes ------------------------------------------------------------------------


def test_GIVEN_a_firmware_THEN_get_set_and_list_print_one_line_each_and_exit_0(capsys, robot, channel):
    with FakeFirmware(channel) as fw:
        rc, out, err = tune(capsys, robot, channel, "get", "kp_vel_nms_per_m")
        assert (rc, out, err) == (0, "kp_vel_nms_per_m = 7.2502 N m s/m OK\n", "")
        rc, out, _ = tune(capsys, robot, channel, "set", "controller.kp_vel_nms_per_m", "8.1")
        assert (rc, out) == (0, "kp_vel_nms_per_m = 8.1 N m s/m APPLIED\n")
        assert fw.values[0] == pytest.approx(8.1, rel=1e-7)
        rc, out, _ = tune(capsys, robot, channel, "list")
        lines = out.splitlines()
        assert rc == 0 and len(lines) == len(PARAMS)
        assert lines[0] == "kp_vel_nms_per_m = 8.1 N m s/m OK" and lines[18] == "max_missed_ticks = 5 ticks OK"
        rc, out, _ = tune(capsys, robot, channel, "--json", "get", "timeout_s")  # host.timeout_s's key
        d = json.loads(out)
        assert rc == 0 and (d["name"], d["key"], d["value"], d["result"]) == (
            "host_timeout_s",
            "host.timeout_s",
            0.5,
            "OK",
        )


@pytest.mark.parametrize(
    "argv, balancing, line",
    [
        (
            ("set", "kp_vel_nms_per_m", "2000"),
            False,
            "kp_vel_nms_per_m = 7.2502 N m s/m OUT_OF_RANGE (asked 2000: range 0..1000 N m s/m)",
        ),
        (
            ("set", "max_missed_ticks", "8"),
            True,
            "max_missed_ticks = 5 ticks NOT_ALLOWED_IN_STATE (asked 8: a safety limit: set it while the robot is "
            "not balancing)",
        ),
        (  # a negative value is a value, not an option
            ("set", "slip_imu_height_m", "-0.5"),
            False,
            "slip_imu_height_m = 0.1 m RESTART_REQUIRED (asked -0.5: read at start-up: edit the robot file and restart "
            "twip-fw)",
        ),
        (
            ("set", "rate_hz", "400"),
            False,
            "rate_hz = 500 Hz RESTART_REQUIRED (asked 400: read at start-up: edit the robot file and restart twip-fw)",
        ),
    ],
)
def test_GIVEN_a_refusal_THEN_one_line_names_the_result_and_the_rule_and_exit_1(
    capsys, robot, channel, argv, balancing, line
):
    with FakeFirmware(channel, balancing=balancing):
        rc, out, err = tune(capsys, robot, channel, *argv)
    assert (rc, out.rstrip("\n"), err) == (1, line, "")


@pytest.mark.parametrize(
    "argv, says",
    [
        (("get", "kp_vel"), "unknown parameter 'kp_vel' (did you mean kp_vel_nms_per_m"),
        (("set", "kp_vel_nms_per_m", "fast"), "set kp_vel_nms_per_m: not a number: 'fast'"),
        (("set", "kp_vel_nms_per_m", "nan"), "not a finite number"),
        (("set", "kp_vel_nms_per_m"), "set: usage: twip tune"),
        (("list", "extra"), "list: usage: twip tune"),
    ],
)
def test_GIVEN_bad_input_THEN_one_line_exit_2_and_nothing_sent(capsys, robot, channel, argv, says):
    with FakeFirmware(channel) as fw:
        rc, out, err = tune(capsys, robot, channel, *argv)
    assert rc == 2 and out == "" and len(err.splitlines()) == 1 and says in err, err
    assert fw.requests == []


def test_GIVEN_no_firmware_on_the_bus_THEN_exit_3_in_one_line(capsys, robot, channel):
    t0 = time.monotonic()
    rc, out, err = tune(capsys, robot, channel, "get", "kp_vel_nms_per_m")
    print(f"no firmware: exit {rc} after {time.monotonic() - t0:.2f} s")
    assert rc == 3 and out == "" and len(err.splitlines()) == 1 and "no FwParams from the firmware" in err, err


def test_GIVEN_a_firmware_whose_table_differs_THEN_twip_tune_refuses_before_sending(capsys, robot, channel):
    with FakeFirmware(channel, table_crc=TABLE_CRC ^ 0x1234) as fw:
        rc, out, err = tune(capsys, robot, channel, "set", "kp_vel_nms_per_m", "8")
    assert rc == 1 and out == "" and len(err.splitlines()) == 1, err
    assert f"(CRC 0x{TABLE_CRC ^ 0x1234:04X}) is not this host's (0x{TABLE_CRC:04X})" in err
    assert fw.requests == []


# -- the handshake and the retry -----------------------------------------------------------------


def _client(channel, **kw):
    from tools.tune.client import open_client

    return open_client({"interface": "virtual", "channel": channel}, **kw)


def test_GIVEN_a_firmware_that_heard_another_requester_THEN_the_handshake_GET_resynchronises_it(channel):
    with FakeFirmware(channel) as fw:
        earlier = can.Bus(interface="virtual", channel=channel)
        tx = E2EProtector(REQ)
        for seq in range(7):  # an earlier requester's frames: the checker holds its alive counter 6
            m = REQ.encode(0, 0, int(ParamOp.GET), 0, 200 + seq, 0.0)
            tx.protect(m.data)
            earlier.send(m)
        earlier.shutdown()
        time.sleep(0.1)
        with _client(channel) as c:
            c.connect()
            r = c.set(by_name("kp_vel_nms_per_m"), 7.5)
    assert r.result == ParamResult.APPLIED and r.tries == 1
    # the handshake's GET (alive 0 after 6: out of sequence) refused and resent; then the SET is OK
    assert [s.name for s, *_ in fw.requests[-3:]] == ["WRONG_SEQUENCE", "OK", "OK"]


def test_GIVEN_a_lost_request_or_answer_THEN_the_set_goes_again_with_the_same_seq_and_value(channel):
    from tools.tune.client import NoAnswer

    with FakeFirmware(channel) as fw:
        with _client(channel, timeout_s=0.2, retries=2) as c:
            c.connect()
            fw.drop_requests = 1  # the first SET never reaches the firmware
            r1 = c.set(by_name("kp_vel_nms_per_m"), 7.5)
            fw.drop_answers = 1  # the second one is applied, but its answer is lost
            r2 = c.set(by_name("ki_vel_nm_per_m"), 1.9)
            fw.drop_requests = 3  # the first send and both retries lost: no answer
            with pytest.raises(NoAnswer, match="after 3 tries"):
                c.set(by_name("ki_vel_nm_per_m"), 2.0)
    assert (r1.result, r1.tries, r2.result, r2.tries) == (ParamResult.APPLIED, 2, ParamResult.APPLIED, 2)
    sets = fw.sets()  # what reached the firmware
    assert [(pid, seq) for _, _, pid, seq, _ in sets] == [(0, r1.seq), (1, r2.seq), (1, r2.seq)]
    assert [v for *_, v in sets] == [7.5, pytest.approx(1.9), pytest.approx(1.9)]  # one Seq, one value
    assert all(st in VALID for st, *_ in sets)  # each retry is a new frame: its alive counter moved on
    assert fw.changes == 2 and fw.values[1] == pytest.approx(1.9)  # the second one applied once


# -- save ------------------------------------------------------------------------------------------


def _diff(a: str, b: str) -> list[str]:
    import difflib

    return [ln for ln in difflib.unified_diff(a.splitlines(), b.splitlines(), lineterm="", n=0) if ln[:1] in "+-"][2:]


def test_GIVEN_tuned_values_THEN_save_rewrites_only_them_keeps_the_comments_and_twip_check_passes(
    capsys, robot, channel
):
    before = robot.read_text()
    tuned = {"kp_vel_nms_per_m": 8.1, "accel_limit_mps2": 1.25, "max_missed_ticks": 7, "max_speed_mps": 1.2}
    with FakeFirmware(channel, values=tuned):
        rc, out, err = tune(capsys, robot, channel, "save")
    assert rc == 0, err
    after = robot.read_text()
    assert _diff(before, after) == [
        "-kp_vel_nms_per_m = 7.2502",
        "+kp_vel_nms_per_m = 8.1",
        "+accel_limit_mps2 = 1.25",
        "-max_missed_ticks = 5         # ticks a device's feedback may be missing before FAULT",
        "+max_missed_ticks = 7         # ticks a device's feedback may be missing before FAULT",
        "+max_speed_mps = 1.2",
    ]
    assert (robot.parent / "robot.toml.bak").read_text() == before
    assert "4 values written" in out
    from tools.robotfile import check

    fw = check(robot).fw  # twip check's reading: the saved values are the firmware's at its next start
    assert (fw.controller.kp_vel_nms_per_m, fw.controller.accel_limit_mps2) == (8.1, 1.25)
    assert (fw.safety.max_missed_ticks, fw.safety.max_speed_mps) == (7, 1.2)
    # a firmware started from the saved file: saving again changes nothing
    with FakeFirmware(channel, values=tuned):
        rc, out, _ = tune(capsys, robot, channel, "save")
    assert rc == 0 and out.strip().endswith("unchanged") and robot.read_text() == after


def test_GIVEN_save_FILE_THEN_the_robot_file_is_untouched_and_FILE_gets_the_values(capsys, robot, channel, tmp_path):
    before = robot.read_text()
    out_file = tmp_path / "tuned.toml"
    with FakeFirmware(channel, values={"kd_pitch_nms_per_rad": 6.5}):
        rc, out, err = tune(capsys, robot, channel, "save", str(out_file))
    assert rc == 0, err
    assert robot.read_text() == before
    assert _diff(before, out_file.read_text()) == ["-kd_pitch_nms_per_rad = 6.0752", "+kd_pitch_nms_per_rad = 6.5"]


def test_GIVEN_a_value_the_robot_file_refuses_THEN_save_writes_nothing(capsys, robot, channel):
    robot.write_text(robot.read_text() + "\n[drives.right]\ntorque_limit_nm = 12.0\n")
    before = robot.read_text()
    assert "torque_limit_nm = 12.0" in before
    # the drives' limit is 12 N m: a firmware holding more (its own check is the range 0.01..1000 N m)
    # gives a file twip check refuses
    with FakeFirmware(channel, values={"torque_limit_nm": 20.0}):
        rc, _, err = tune(capsys, robot, channel, "save")
    assert rc == 1 and "would not pass twip check" in err and "torque_limit_nm" in err, err
    assert robot.read_text() == before and not (robot.parent / "robot.toml.bak").exists()


# -- watch -------------------------------------------------------------------------------------------


def test_GIVEN_watch_THEN_it_prints_the_values_then_each_change_and_the_counters(capsys, robot, channel):
    with FakeFirmware(channel) as fw:
        from tools.tune.client import open_client

        def other():  # another requester sets a gain while watch runs
            time.sleep(1.0)
            with open_client({"interface": "virtual", "channel": channel}) as c:
                c.connect()
                c.set(by_name("kp_pitch_nm_per_rad"), 45.0)

        t = threading.Thread(target=other)
        t.start()
        rc, out, _ = tune(capsys, robot, channel, "--duration", "2", "watch")
        t.join()
    lines = out.splitlines()
    assert rc == 0 and lines[: len(PARAMS)][3] == "kp_pitch_nm_per_rad = 43.4475 N m/rad OK"
    assert "kp_pitch_nm_per_rad = 45 N m/rad APPLIED" in lines[len(PARAMS) :]
    # the other requester's handshake GET was refused (E2E_REJECTED: watch's LIST had moved the
    # firmware's counter on), then its SET applied
    assert "counters: changes 1, refused 1, dropped 0" in lines
    assert fw.changes == 1
