"""``twip tune``: read and set the firmware's parameters over the bus while it runs, and save the
values in force into the robot file (docs/tune.md). The client is :mod:`tools.tune.client`, the
writer :mod:`tools.tune.save`.

Exit codes: 0 answered (OK, APPLIED), 1 refused by the firmware (or its parameter table is not
this host's), 2 bad input (nothing sent), 3 no answer (no firmware on this bus)."""

from __future__ import annotations

import argparse
import json
import math
import sys

from ..busopts import add_bus_args

ACTIONS = ("list", "get", "set", "save", "watch")
#: the words each action takes after it
_WORDS = {"list": (0, 0), "get": (1, 1), "set": (2, 2), "save": (0, 1), "watch": (0, 0)}
_USAGE = "list | get NAME | set NAME VALUE | save [FILE] | watch"
#: watch: FwParams missing this long (its cycle is 100 ms) is said once, in s
SILENT_S = 2.0


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not 0.0 < v < float("inf"):
        raise argparse.ArgumentTypeError(f"must be > 0 s, got {text}")
    return v


def _retries(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if not 0 <= v <= 10:
        raise argparse.ArgumentTypeError(f"must be in 0..10, got {v}")
    return v


def add_subparser(sub) -> None:
    p = sub.add_parser(
        "tune",
        help="read and set the firmware's gains and limits while it runs; save them into the robot file",
        description="The firmware's parameters over the bus (ParamReq / ParamAns, E2E protected): list "
        "them with their values in force, get one, set one (the firmware's rules: gains and reference "
        "limits also while balancing, each change bounded; safety limits only while not balancing; "
        "start-up settings never), save the values in force into the robot file (comments and layout "
        "kept; twip check accepts the result), or watch the changes. One line per answer: the "
        "parameter, the value in force, its unit and the firmware's result. Exit 0 answered, 1 refused "
        "by the firmware, 2 bad input, 3 no answer. docs/tune.md.",
        usage=f"twip tune --config ROBOT.TOML [options] {{{_USAGE}}}",
    )
    p.add_argument("--config", required=True, metavar="ROBOT.TOML", help="the robot file (its [bus]; save writes it)")
    p.add_argument(
        "action",
        choices=ACTIONS,
        metavar="ACTION",
        help="list: every parameter and its value in force; get NAME; set NAME VALUE (in the parameter's "
        "unit); save [FILE]: the values in force into the robot file (in place, the old one kept as "
        "FILE.bak) or into FILE; watch: the changes and the firmware's counters as they happen (Ctrl-C ends)",
    )
    p.add_argument(
        "words",
        nargs="*",
        metavar="NAME|VALUE|FILE",
        help="NAME: the field name (kp_vel_nms_per_m) or the robot file's key (controller.kp_vel_nms_per_m); "
        "VALUE: a number in the parameter's unit; FILE: where save writes",
    )
    p.add_argument(
        "--timeout",
        type=_positive,
        default=0.5,
        metavar="S",
        help="wait this long for each answer before the request goes again (default 0.5 s)",
    )
    p.add_argument(
        "--retries",
        type=_retries,
        default=2,
        metavar="N",
        help="send a request at most N more times when no answer came (default 2; the same Seq and value)",
    )
    p.add_argument(
        "--duration",
        type=_positive,
        metavar="S",
        help="watch: end after S seconds (default: until Ctrl-C)",
    )
    p.add_argument("--json", action="store_true", help="one JSON object per answer instead of the text line")
    add_bus_args(p)
    p.set_defaults(func=_do_tune)


def _do_tune(args) -> int:
    from ..errors import UsageError

    lo, hi = _WORDS[args.action]
    if not lo <= len(args.words) <= hi:
        raise UsageError(f"{args.action}: usage: twip tune --config ROBOT.TOML {_USAGE}")
    from hal.bus import BusOpenError
    from hal.robotfile import RobotFileError, load

    from ..busopts import with_bus_options
    from ..tune.client import TuneError, open_client

    param = _param_named(args.words[0]) if args.action in ("get", "set") else None
    value = 0.0
    if args.action == "set":
        assert param is not None
        try:
            value = float(args.words[1])
        except ValueError:
            raise UsageError(f"set {param.name}: not a number: {args.words[1]!r}") from None
        if not math.isfinite(value) or abs(value) > 3.4e38:
            raise UsageError(f"set {param.name}: not a finite number a float32 holds: {args.words[1]!r}")
    try:
        rf = load(args.config)
    except RobotFileError as exc:
        raise UsageError(str(exc)) from None
    rf = with_bus_options(rf, args)
    if args.action == "save":
        _check_target(args)
    try:
        client = open_client(rf.bus.kwargs(), args.timeout, args.retries)
    except BusOpenError as exc:
        raise UsageError(f"cannot open the bus: {exc}") from None
    try:
        client.connect()
        if args.action == "list":
            replies = client.list()
            for r in replies:
                _print(args, r)
            return 0 if all(r.ok for r in replies) else 1
        if args.action == "get":
            assert param is not None
            r = client.get(param)
            _print(args, r)
            return 0 if r.ok else 1
        if args.action == "set":
            assert param is not None
            r = client.set(param, value)
            _print(args, r)
            return 0 if r.ok else 1
        if args.action == "save":
            return _save(args, client)
        return _watch(args, client)
    except TuneError as exc:
        print(f"twip tune: error: {exc}", file=sys.stderr)
        return exc.code
    finally:
        client.close()


def _param_named(name: str):
    """The parameter ``name`` names (tools.tune.client.resolve); UsageError with the nearest names."""
    from ..errors import UsageError
    from ..tune.client import resolve

    try:
        return resolve(name)
    except ValueError as exc:
        raise UsageError(str(exc)) from None


def _print(args, r) -> None:
    print(json.dumps(r.as_dict()) if args.json else r.line(), flush=True)


def _check_target(args) -> None:
    from pathlib import Path

    from ..errors import UsageError

    out = Path(args.words[0]) if args.words else Path(args.config)
    if out.is_dir():
        raise UsageError(f"save {out}: a directory; give the file to write")
    if not out.parent.is_dir():
        raise UsageError(f"save {out}: no such directory {out.parent}")


def _save(args, client) -> int:
    from ..tune.save import write_saved

    replies = client.list()
    bad = [r for r in replies if not r.ok or r.info is None]
    if bad:
        for r in bad:
            _print(args, r)
        print("twip tune: error: save: not every value in force could be read; nothing written", file=sys.stderr)
        return 1
    values = [(r.info, r.value) for r in replies]
    out = args.words[0] if args.words else None
    try:
        res = write_saved(args.config, values, out)
    except ValueError as exc:
        print(f"twip tune: error: save: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps({"save": res.as_dict()}))
        return 0
    for key, was, now in res.changed:
        print(f"{key}: {'(absent)' if was is None else was} -> {now}")
    for k in res.commented:
        print(f"controller.{k}: commented out (the gains in force replace the design)")
    bak = f" (the old file: {res.backup})" if res.backup is not None and res.changed else ""
    n = len(res.changed)
    print(f"{res.path}: {n} value{'s' if n != 1 else ''} written{bak}" if n else f"{res.path}: unchanged")
    return 0


def _watch(args, client) -> int:
    import threading
    import time

    from hal.protocol_enums import ParamOp, ParamResult

    from ..tune.client import PARAMS, Reply, wire_value

    for r in client.list():
        _print(args, r)
    lock = threading.Lock()

    def heard(ans) -> None:  # every change on the bus, whoever asked for it
        if ans.result != ParamResult.APPLIED:
            return
        info = PARAMS[ans.id] if 0 <= ans.id < len(PARAMS) else None
        with lock:
            _print(args, Reply(int(ParamOp.SET), info, ans.id, ans.seq, ans.result, wire_value(ans.value)))

    client.listeners.append(heard)
    last = None
    silent = False
    t_end = None if args.duration is None else time.monotonic() + args.duration
    try:
        while t_end is None or time.monotonic() < t_end:
            fw = client.wait_fw(0.5)
            if fw is None:
                if not silent and client.fw_t is not None and time.monotonic() - client.fw_t > SILENT_S:
                    silent = True  # said once, until it is back
                    print(f"twip tune: no FwParams for {SILENT_S:g} s: the firmware is gone or silent", file=sys.stderr)
                continue
            if silent:
                silent = False
                print("twip tune: FwParams again", file=sys.stderr)
            now = (fw.changes, fw.refused, fw.dropped)
            if now != last:
                last = now
                with lock:
                    if args.json:
                        print(json.dumps({"fw_params": fw.as_dict()}), flush=True)
                    else:
                        print(f"counters: changes {fw.changes}, refused {fw.refused}, dropped {fw.dropped}", flush=True)
    except KeyboardInterrupt:
        pass
    return 0
