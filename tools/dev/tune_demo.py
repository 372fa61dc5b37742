"""``python -m tools.dev.tune_demo``: twip tune and twip live --tune against twip-fw and twip-sim in
lockstep over udp_multicast on loopback, the figures of docs/tune.md.

1. **The refusal table:** while the robot balances (the simulator's host enables it), one request
   of each kind: applied, out of range, too large a step, a safety limit, a start-up setting, an
   unknown name (``twip tune``'s own refusal, nothing sent) and an unknown id, a bad CRC, a replayed
   alive counter (those three sent raw with python-can), and twip tune without a firmware: the
   firmware's result, ``twip tune``'s line and exit code (or, raw, the ParamAns it answered).
2. **Save, then restart:** two gains set, ``twip tune save`` into a copy of the robot file, the
   firmware stopped and started again from the saved file: the values in force then, and the diff
   of the file (comments kept).
3. **Foxglove:** ``twip live --tune --host 0.0.0.0 --token ...``: a WebSocket client speaking the
   Foxglove protocol (tools/host/wsclient.py) gets and sets before its login (refused, nothing
   sent) and after it; and ``twip live --tune --host 0.0.0.0`` without a token (refused).

Prints Markdown. About a minute here (each ``twip`` command is a process of its own: 1-2 s of start-up
on this loaded machine). ``--only table|save|foxglove`` runs one part. The same steps, shorter, are
the test tests/test_tune_bus.py.
"""

from __future__ import annotations

import argparse
import asyncio
import difflib
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "table2-twip.toml"
PLAN = "[plan]\nduration_s = 3600.0\n[[step]]\nt_s = 0.0\nspeed_mps = 0.0\n"


class Rig:
    """twip-sim (its host enables the firmware at once and holds it standing) and twip-fw in lockstep
    on a fresh udp_multicast group and port; ``config``: the robot file both read (a copy with
    ``[loop] realtime = false``)."""

    def __init__(self, workdir: Path, scenario: str = "ramp-standstill") -> None:
        from hal.bus import unique_udp_channel

        from ..busrun import bus_args
        from ..procs import ProcessGroup

        self.dir = workdir
        self.cfg = unique_udp_channel()
        self.bus = bus_args(self.cfg)
        self.config = workdir / "robot.toml"
        self.config.write_text(EXAMPLE.read_text().replace("realtime = true ", "realtime = false"))
        (workdir / "plan.toml").write_text(PLAN)
        self.scenario = scenario
        self.pg = ProcessGroup(grace_s=3.0)
        self.runs = 0

    def __enter__(self) -> Rig:
        self.pg.__enter__()
        self.start(self.config)
        return self

    def __exit__(self, *exc: object) -> None:
        self.pg.__exit__(*exc)

    def start(self, config: Path) -> None:
        """twip-sim and twip-fw from ``config`` (its [bus] overridden by the rig's); returns once the
        firmware balances (the simulator's host enabled it)."""
        py = sys.executable
        self.runs += 1
        sim = [py, "-m", "sim_bus.main", self.scenario, "--config", str(config), *self.bus]
        sim += ["--plan", str(self.dir / "plan.toml"), "--idle-timeout", "60", "--max-wall", "900"]
        self.pg.start(f"sim{self.runs}", sim, cwd=str(ROOT))
        if self.pg.wait_line(f"sim{self.runs}", '{"ready"', 300) is None:
            raise RuntimeError(f"twip-sim did not start: {self.pg.procs[f'sim{self.runs}'].stderr[-600:]}")
        fw = [py, "-m", "firmware_py.main", "--config", str(config), *self.bus, "--no-realtime"]
        self.pg.start(f"fw{self.runs}", [*fw, "--ticks", "3000000", "--json"], cwd=str(ROOT))
        self.wait_state("BALANCING", 120.0)

    def restart(self, config: Path) -> None:
        """The firmware stopped (the simulator ends with it: it follows the firmware's Syncs) and both
        started again from ``config``."""
        self.pg.stop(f"fw{self.runs}")
        self.pg.stop(f"sim{self.runs}")
        self.start(config)

    def listen(self, names: tuple) -> Any:
        from hal.bus import open_node_bus
        from hal.dbc import default_database

        db = default_database()
        ids = {db.get_message_by_name(n).frame_id for n in names}
        return open_node_bus(None, read_ids=ids, ignore_ids={m.frame_id for m in db.messages} - ids, **self.kwargs())

    def kwargs(self) -> dict:
        return {**self.cfg.as_kwargs(), "hop_limit": 0}

    def wait_state(self, state: str | None, timeout_s: float) -> str:
        """Wait for a FwStatus (in ``state`` when given); the state heard."""
        from hal.codec import CodecSet
        from hal.dbc import default_database
        from hal.protocol_enums import FwState

        st = CodecSet(default_database())["FwStatus"]
        bus = self.listen(("FwStatus",))
        t_end = time.monotonic() + timeout_s
        try:
            while time.monotonic() < t_end:
                m = bus.recv(0.5)
                if m is None or m.arbitration_id != st.frame_id:
                    continue
                now = FwState(int(st.decode(m.data)[0])).name
                if state is None or now == state:
                    return now
        finally:
            bus.shutdown()
        raise RuntimeError(f"twip-fw: no FwStatus {state or ''} within {timeout_s:g} s")

    def tune(self, *argv: str, config: Path | None = None) -> tuple[int, str, str]:
        """``twip tune`` (a process of its own) on the rig's bus: (exit code, stdout, stderr)."""
        cmd = [sys.executable, "-m", "tools.cli", "tune", "--config", str(config or self.config), *self.bus, *argv]
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
        return r.returncode, r.stdout.strip(), r.stderr.strip()


class Raw:
    """A requester that sends ParamReq frames as given (python-can), and reads the answers."""

    def __init__(self, rig: Rig) -> None:
        from hal.codec import CodecSet
        from hal.dbc import default_database
        from hal.paramreq import ParamAnsRx, ParamReqTx

        codecs = CodecSet(default_database())
        self.tx = ParamReqTx(codecs)
        self.tx.seq = 100
        self.rx = ParamAnsRx(codecs)
        self.bus = rig.listen(("ParamAns",))

    def send(self, data: bytes, seq: int, wait_s: float = 2.0) -> Any:
        import can

        from hal.dbc import default_database

        fid = default_database().get_message_by_name("ParamReq").frame_id
        self.bus.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        t_end = time.monotonic() + wait_s
        while time.monotonic() < t_end:
            m = self.bus.recv(0.2)
            if m is not None and m.arbitration_id == self.rx.frame_id:
                a = self.rx.check(m.data)
                if a.valid and a.seq == seq:
                    return a
        return None

    def request(self, op: int, pid: int, value: float = 0.0) -> tuple[bytes, Any]:
        seq = self.tx.seq
        data = bytes(self.tx.encode(op, pid, value).data)
        return data, self.send(data, seq)

    def close(self) -> None:
        self.bus.shutdown()


def refusal_table(rig: Rig) -> list[dict]:
    """The table's rows: case, what was sent, the firmware's result, twip tune's line, exit code."""
    from hal.paramreq import result_name
    from hal.protocol_enums import ParamOp, ParamResult

    rows = []

    def cli(case: str, *argv: str) -> None:
        rc, out, err = rig.tune(*argv)
        line = out or err
        result = next((w for w in line.split() if w in ParamResult.__members__), "-")
        rows.append({"case": case, "sent": "twip tune " + " ".join(argv), "result": result, "line": line, "exit": rc})

    cli("applied (a gain while balancing, within the step)", "set", "kp_vel_nms_per_m", "8")
    cli("out of range", "set", "kp_vel_nms_per_m", "2000")
    cli("a step too large while balancing", "set", "kp_vel_nms_per_m", "20")
    cli("a safety limit while BALANCING", "set", "max_missed_ticks", "8")
    cli("a start-up setting", "set", "rate_hz", "400")
    cli("an unknown name (refused by twip tune, nothing sent)", "get", "kp_vel")
    raw = Raw(rig)
    try:
        raw.request(ParamOp.GET, 0)  # the handshake of this new requester (answered E2E_REJECTED or OK)
        raw.request(ParamOp.GET, 0)

        def row(case: str, sent: str, ans: Any) -> None:
            res = "no answer" if ans is None else result_name(ans.result)
            line = "-" if ans is None else f"ParamAns: {ans.describe()}"
            rows.append({"case": case, "sent": sent, "result": res, "line": line, "exit": "-"})

        _, ans = raw.request(ParamOp.GET, 200)
        row("an unknown id (raw)", "GET Id 200", ans)
        seq = raw.tx.seq
        bad = bytearray(raw.tx.encode(ParamOp.SET, 0, 9.0).data)
        bad[0] ^= 0xFF
        row("a bad CRC (raw)", f"SET kp_vel_nms_per_m 9, byte 0 ^ 0xFF (seq {seq})", raw.send(bytes(bad), seq))
        raw.request(ParamOp.GET, 0)  # a valid frame, answered OK ...
        seq = raw.tx.seq
        frame = bytes(raw.tx.encode(ParamOp.SET, 0, 8.5).data)
        first = raw.send(frame, seq)
        again = raw.send(frame, seq)  # ... and the same frame again: its alive counter repeated
        rows.append(
            {
                "case": "a replayed alive counter (raw)",
                "sent": f"SET kp_vel_nms_per_m 8.5, then the same 8 bytes again (seq {seq})",
                "result": "-" if again is None else result_name(again.result),
                "line": f"first: {first.describe() if first else 'no answer'}; again: "
                + (again.describe() if again else "no answer"),
                "exit": "-",
            }
        )
    finally:
        raw.close()
    # no firmware on the bus: a group and port nobody uses
    from hal.bus import unique_udp_channel

    from ..busrun import bus_args

    empty = bus_args(unique_udp_channel())
    cmd = [sys.executable, "-m", "tools.cli", "tune", "--config", str(rig.config), *empty, "get", "kp_vel_nms_per_m"]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    rows.append(
        {
            "case": "no firmware on the bus",
            "sent": "twip tune get kp_vel_nms_per_m (another group and port)",
            "result": "-",
            "line": r.stderr.strip(),
            "exit": r.returncode,
        }
    )
    return rows


def save_restart(rig: Rig) -> dict:
    """Two values set, saved into a copy, the firmware restarted from it: the values then, the diff."""
    saved = rig.dir / "tuned.toml"
    sets = {"kp_vel_nms_per_m": "8.25", "accel_limit_mps2": "0.9"}
    lines = [rig.tune("set", k, v)[1] for k, v in sets.items()]
    rc, out, err = rig.tune("save", str(saved))
    check = subprocess.run(
        [sys.executable, "-m", "tools.cli", "check", str(saved)], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    rig.restart(saved)
    after = {k: " ".join(x for x in rig.tune("get", k, config=saved)[1:] if x) for k in sets}
    diff = list(
        difflib.unified_diff(
            rig.config.read_text().splitlines(), saved.read_text().splitlines(), "robot.toml", "tuned.toml", lineterm=""
        )
    )
    return {
        "set": lines,
        "save": {"exit": rc, "out": out, "err": err},
        "check": {
            "exit": check.returncode,
            "first_line": check.stdout.splitlines()[0] if check.stdout else check.stderr,
        },
        "after_restart": after,
        "diff": diff,
    }


def foxglove(rig: Rig) -> dict:
    """twip live --tune on every address with a token: a client before and after its login."""
    from ..host.wsclient import FoxgloveClient
    from ..procs import ProcessGroup

    token = "demo-token"
    bus = [a.replace("--port", "--bus-port") for a in rig.bus]
    argv = [sys.executable, "-m", "tools.cli", "live", "--config", str(rig.config), *bus, "--nice", "0"]
    no_token = subprocess.run(
        [*argv, "--tune", "--host", "0.0.0.0"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    out: dict[str, Any] = {"without_token": {"exit": no_token.returncode, "err": no_token.stderr.strip()}}
    with ProcessGroup(grace_s=3.0) as pg:
        pg.start("live", [*argv, "--tune", "--host", "0.0.0.0", "--port", "0", "--token", token], cwd=str(ROOT))
        line = pg.wait_line("live", '{"ready"', 120)
        if line is None:
            raise RuntimeError(f"twip live --tune did not start: {pg.procs['live'].stderr[-600:]}")
        ready = json.loads(line)["ready"]
        url = f"ws://127.0.0.1:{ready['port']}"

        async def session() -> dict:
            async with FoxgloveClient(url) as c:
                r: dict[str, Any] = {"capabilities": c.server_info["capabilities"]}
                r["get_before_login"] = await c.get_parameters(["kp_vel_nms_per_m"])
                r["set_before_login"] = await c.set_parameters({"kp_vel_nms_per_m": 8.6})
                r["login_wrong"] = await c.call("/tune/login", {"token": "guess"})
                r["login"] = await c.call("/tune/login", {"token": token})
                r["get"] = await c.get_parameters(["kp_vel_nms_per_m", "accel_limit_mps2"])
                r["set"] = await c.set_parameters({"kp_vel_nms_per_m": 8.6})
                r["set_out_of_range"] = await c.set_parameters({"kp_vel_nms_per_m": 5000.0})
                await asyncio.sleep(0.3)
                r["statuses"] = [s.get("message") for s in c.statuses]
                return r

        out["session"] = asyncio.run(session())
        pg.stop("live")
        out["live_end"] = pg.procs["live"].stdout.strip().splitlines()[-1:]
        out["live_log"] = [ln for ln in pg.procs["live"].stderr.splitlines() if "refused" in ln]
    out["get_by_twip_tune"] = rig.tune("get", "kp_vel_nms_per_m")[1]
    return out


def _md_table(rows: list[dict]) -> str:
    head = "| case | sent | result | twip tune's line (or the ParamAns) | exit |\n|---|---|---|---|---|"
    body = [f"| {r['case']} | `{r['sent']}` | {r['result']} | `{r['line']}` | {r['exit']} |" for r in rows]
    return "\n".join([head, *body])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.dev.tune_demo", description=__doc__.split("\n")[0])
    ap.add_argument("--only", choices=("table", "save", "foxglove"), help="run one part (default: all three)")
    ap.add_argument("--json", action="store_true", help="print the results as one JSON object instead of Markdown")
    args = ap.parse_args(argv)
    res: dict[str, Any] = {}
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="twip-tune-demo-") as tmp:
        with Rig(Path(tmp)) as rig:
            if args.only in (None, "table"):
                res["table"] = refusal_table(rig)
            if args.only in (None, "foxglove"):
                res["foxglove"] = foxglove(rig)
            if args.only in (None, "save"):
                res["save"] = save_restart(rig)
    res["wall_s"] = round(time.monotonic() - t0, 1)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    if "table" in res:
        print("## Refusals (lockstep, udp_multicast)\n")
        print(_md_table(res["table"]))
    if "foxglove" in res:
        print("\n## Foxglove\n\n```json")
        print(json.dumps(res["foxglove"], indent=1))
        print("```")
    if "save" in res:
        s = res["save"]
        print("\n## Save, then restart\n")
        print("\n".join(s["set"]))
        print(f"\ntwip tune save -> exit {s['save']['exit']}:\n{s['save']['out'] or s['save']['err']}")
        print(f"twip check: exit {s['check']['exit']}, {s['check']['first_line']}")
        print("after the restart: " + "; ".join(s["after_restart"].values()))
        print("\n```diff\n" + "\n".join(s["diff"]) + "\n```")
    print(f"\n({res['wall_s']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
