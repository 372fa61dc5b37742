"""``twip host``'s body: the robot file, the input, the bus, the node, the view; until the input
ends (a plan's end), the operator quits, or a signal."""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from typing import Any

from tools.errors import UsageError

INPUTS = ("keyboard", "plan", "gamepad", "foxglove")


def parse_input(words: list[str]) -> tuple[str, str | None]:
    """``--input KIND [FILE]`` -> (kind, file); UsageError on a bad one."""
    if not words:
        raise UsageError("--input: give one of " + ", ".join(INPUTS))
    kind, rest = words[0], words[1:]
    if kind not in INPUTS:
        raise UsageError(f"--input: unknown input {kind!r}; choose from {', '.join(INPUTS)}")
    if kind == "plan":
        if len(rest) != 1:
            raise UsageError("--input plan: give the plan file: --input plan FILE")
        return kind, rest[0]
    if rest:
        raise UsageError(f"--input {kind}: takes no file (got {' '.join(rest)})")
    return kind, None


def _bus_kwargs(rf: Any) -> dict:
    kw = dict(rf.bus.kwargs())
    if (kw.get("interface") or "") == "udp_multicast":
        kw.setdefault("hop_limit", 0)  # kept on this host, as every twip program does
    return kw


def open_host_bus(rf: Any, clock: str) -> Any:
    """The robot file's bus as the host's node: its own frames and everything it does not read are
    dropped in the kernel where the transport can (socketcan filters, udp_multicast BPF), so the
    host's Python sees a few hundred frames a second, not the control loop's thousands."""
    from hal.bus import open_node_bus
    from hal.dbc import default_database

    from .node import read_names

    db = default_database()
    ids = {m.name: m.frame_id for m in db.messages}
    read = {ids[n] for n in read_names(clock)}
    own = {ids["DriveCmd"], ids["Heartbeat_HOST"]}
    return open_node_bus(None, own, ignore_ids=set(ids.values()) - read - own, read_ids=read, **_bus_kwargs(rf))


def run_host(args) -> int:
    from hal.bus import BusOpenError
    from hal.plan import PlanError, check_limits
    from hal.plan import load as load_plan
    from hal.robotfile import RobotFileError, load

    from ..busopts import with_bus_options
    from .logic import HostLimits, HostLogic
    from .node import HostNode

    kind, path = parse_input(args.input)
    try:
        rf = load(args.config)
    except RobotFileError as exc:
        raise UsageError(str(exc)) from None
    rf = with_bus_options(rf, args)
    extra = {}
    if kind == "foxglove":
        from .foxglove_input import INPUT_TIMEOUT_S

        extra["input_timeout_s"] = INPUT_TIMEOUT_S  # the Teleop panel at 10 Hz: a message every 0.1 s
    limits = HostLimits.from_host_table(rf.host, **extra)
    # every check of the input before the bus is opened: a bad input sends nothing
    plan = None
    if kind == "plan":
        try:
            plan = load_plan(path)
            check_limits(plan, limits.max_speed_mps, limits.max_yaw_rate_rps, path)
        except PlanError as exc:
            raise UsageError(str(exc)) from None
    pad = mapping = None
    if kind == "gamepad":
        try:
            from . import gamepad as gp
        except ImportError as exc:
            raise UsageError(f'--input gamepad needs evdev ({exc.name}): pip install "twip[host]"') from None
        try:
            if args.list:
                return gp.list_pads(args.duration)
            pad, mapping = gp.choose(gp.find_pads() if args.pad is None else [], args.mapping, args.pad)
        except gp.MappingError as exc:
            raise UsageError(str(exc)) from None
    elif args.list:
        raise UsageError("--list: with --input gamepad (the pads connected, their axes and buttons)")
    fox = None
    token = None
    if kind == "foxglove":
        from ..foxglove_access import require_token, token_from

        token = token_from(args.token)
        try:
            require_token(args.foxglove_bind, token, "--foxglove-bind")
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        try:
            import foxglove  # noqa: F401 - the extra, before anything is opened
        except ImportError as exc:
            raise UsageError(f'--input foxglove needs foxglove-sdk ({exc.name}): pip install "twip[tools]"') from None
    try:
        bus = open_host_bus(rf, args.clock)
    except BusOpenError as exc:
        raise UsageError(str(exc)) from None
    events: list[dict] = []
    log_f = open(args.event_log, "a", encoding="utf-8") if args.event_log else None  # noqa: SIM115

    def note(what: str, **kw) -> None:
        rec = {"t": time.time(), "event": what, **kw}
        events.append(rec)
        if log_f is not None:
            log_f.write(json.dumps(rec) + "\n")
            log_f.flush()

    node = HostNode(bus, HostLogic(limits), clock=args.clock)
    stop = threading.Event()

    def on_signal(signum, _frame):
        note("signal", signum=int(signum))
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, on_signal)
    note("start", input=kind, clock=args.clock, limits=limits.__dict__)
    kb = plan_in = view = gpi = None
    pad_gone = False
    try:
        if plan is not None:
            from .inputs import PlanInput

            plan_in = PlanInput(plan)
            node.polls.append(plan_in)
        node.start()
        if kind != "foxglove" and args.json:  # listening: the firmware may start (twip run waits for it)
            print(json.dumps({"ready": {"input": kind, "clock": args.clock}}), flush=True)
        if kind == "foxglove":
            from .foxglove_input import FoxgloveInput

            fox = FoxgloveInput(node, args.foxglove_bind, args.foxglove_port, token)
            port = fox.start()
            url = f"ws://{args.foxglove_bind}:{port}"
            print(json.dumps({"ready": {"ws": url, "port": port, "token": bool(token)}}), flush=True)
            note("foxglove", ws=url, token=bool(token))
        if pad is not None:
            from .gamepad import GamepadInput

            gpi = GamepadInput(node, pad, mapping, limits.max_speed_mps, limits.max_yaw_rate_rps)
            orig = node.act

            def pad_act(what: str) -> None:
                note("button", action=what)
                orig(what)

            node.act = pad_act  # type: ignore[method-assign]
            threading.Thread(target=gpi.run, name="host-gamepad", daemon=True).start()
            note("gamepad", pad=pad.name, path=pad.path, mapping=mapping.name)
            if not args.no_view:
                from .view import TerminalView

                view = TerminalView(
                    node, stream=sys.stderr, footer=f"pad {pad.name} ({pad.path}), mapping {mapping.name}"
                )
                view.start()
        if kind == "keyboard":
            from .inputs import KEYS, KeyboardInput

            kb = KeyboardInput(node, limits.max_speed_mps, limits.max_yaw_rate_rps)
            orig_act = node.act

            def act(what: str) -> None:
                note("key", action=what)
                orig_act(what)

            node.act = act  # type: ignore[method-assign]
            kb.__enter__()
            threading.Thread(target=kb.run, name="host-keyboard", daemon=True).start()
            if not args.no_view:
                from .view import TerminalView

                view = TerminalView(node, footer="keys: " + KEYS)
                view.start()
        elif not args.no_view and view is None:
            from .view import TerminalView

            view = TerminalView(node, stream=sys.stderr)
            view.start()
        while not stop.wait(0.05):
            if plan_in is not None and plan_in.done.is_set():
                note("plan ended")
                break
            if gpi is not None and gpi.closed.is_set() and not pad_gone:
                pad_gone = True
                note("gamepad gone")  # an input loss: the references ramp to zero, the host goes on
            if kb is not None and kb.quit.is_set():
                note("quit")
                break
            if kb is not None and kb.closed.is_set():
                # the terminal is gone: an input loss; once the references are zero, the host ends
                lg = node.logic
                if lg.input_lost and lg.v_ref_mps == 0.0 and lg.yaw_rate_ref_rps == 0.0:
                    note("terminal closed")
                    break
            if args.duration and node.now() >= args.duration:
                note("duration")
                break
    finally:
        if fox is not None:
            fox.stop()
            for r in fox.refusals:
                note("refused", **{k: v for k, v in r.items() if k != "t"})
            for t, svc in fox.calls:
                note("service", service=svc, at=t)
        if view is not None:
            view.stop()
        node.stop()
        if kb is not None:
            kb.__exit__(None, None, None)
        bus.shutdown()
        note("stop", sent=node.sent, send_errors=node.send_errors)
        if log_f is not None:
            log_f.close()
    if args.json:
        print(json.dumps({"host": {"sent": node.sent, "send_errors": node.send_errors, "rx_frames": node.rx_frames}}))
    return 0
