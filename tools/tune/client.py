"""The client of the firmware's parameters over the bus (ParamReq / ParamAns / FwParams, dbc/twip.dbc):
what ``twip tune`` and ``twip live --tune`` send and read. docs/tune.md.

* **The firmware first.** :meth:`TuneClient.connect` waits for a FwParams frame (the firmware sends
  it every 100 ms) and compares its ``TableCrc`` with :data:`hal.param_table.TABLE_CRC`: a firmware
  whose parameter table differs from this host's (another version: ids that name other parameters)
  is refused before anything is sent (:class:`TableMismatch`). No FwParams within the wait: no
  firmware there (:class:`NoAnswer`).
* **The handshake.** A new requester starts its alive counter at 0 while the firmware's E2E checker
  of ParamReq still holds the counter of the requester before it: the first frame is likely
  refused (E2E_REJECTED) and the checker resynchronises on it. So the client opens with a GET,
  and any request answered E2E_REJECTED is sent once more as a new frame (same Seq): that answer
  says the firmware did not act on it.
* **Matching.** Each request carries a sequence number (``Seq``, starting at a random value per
  client, +1 per request) that the answer echoes; an answer counts only with this request's Seq and
  Id, and only when its own E2E check (the firmware protects its answers) passes.
* **Retries.** No answer within ``timeout_s``: the same request (same Seq, same value: a SET sets
  an absolute value, so applying it twice is applying it once) is sent again as a new frame, at
  most ``retries`` times, then :class:`NoAnswer`. A request answered BUSY (the firmware's rate
  limit) is sent again after a pause, within the same budget. A late answer to an earlier try has
  the same Seq and is taken as this request's.

One request at a time (a lock): the firmware answers one request per tick, and a requester with
several in flight would only meet its rate limit. The receive side runs in a thread of its own,
which also keeps the last FwParams and hands every valid answer heard (other requesters' too: every
change is on the bus) to :attr:`TuneClient.listeners`.
"""

from __future__ import annotations

import difflib
import math
import os
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from hal.codec import CodecSet
from hal.dbc import default_database
from hal.param_table import PARAMS, TABLE_CRC, ParamInfo, max_step
from hal.paramreq import ParamAnsRx, ParamAnswer, ParamReqTx, result_name
from hal.protocol_enums import ParamOp, ParamResult

__all__ = [
    "TuneClient",
    "TuneError",
    "NoAnswer",
    "TableMismatch",
    "Reply",
    "FwParamsCounters",
    "resolve",
    "f32",
    "f32_text",
    "wire_value",
    "EXIT_OK",
    "EXIT_REFUSED",
    "EXIT_BAD_INPUT",
    "EXIT_NO_ANSWER",
]

#: ``twip tune``'s exit codes: answered (OK, APPLIED), refused by the firmware (or a table that
#: differs), bad input (nothing sent), no answer (no firmware on this bus)
EXIT_OK, EXIT_REFUSED, EXIT_BAD_INPUT, EXIT_NO_ANSWER = 0, 1, 2, 3

#: an answer's default wait, in s: the firmware answers within a tick or two (2-4 ms at 500 Hz); a
#: shared machine stalls a process 50-140 ms
TIMEOUT_S = 0.5
#: sends of a request after the first when no answer came
RETRIES = 2
#: how long :meth:`TuneClient.connect` waits for FwParams (cycle 100 ms), in s
CONNECT_WAIT_S = 2.0
#: the pause before a request answered BUSY goes again, in s (the rate limit's window is a tick)
BUSY_PAUSE_S = 0.02
#: the largest magnitude a float32 holds
_F32_MAX = 3.4028234663852886e38

_OK_RESULTS = (int(ParamResult.OK), int(ParamResult.APPLIED))


class TuneError(Exception):
    """A one-line failure of a tuning request; ``code``: twip tune's exit code."""

    code = EXIT_REFUSED


class NoAnswer(TuneError):
    """The firmware did not answer (not running, another bus, not this protocol)."""

    code = EXIT_NO_ANSWER


class TableMismatch(TuneError):
    """The firmware's parameter table is not this host's (FwParams_TableCrc differs)."""

    code = EXIT_REFUSED


def f32(x: float) -> float:
    """``x`` rounded to the nearest float32 (what the bus carries)."""
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


def f32_text(x: float) -> str:
    """The shortest decimal that reads back as the float32 ``x`` (``2.3``, not 2.299999952316284)."""
    if math.isnan(x) or math.isinf(x):
        return str(x)
    target = f32(x)
    for digits in range(1, 10):
        v = float(f"{target:.{digits}g}")
        if f32(v) == target:
            break
    else:
        v = target
    s = repr(v)  # 2000.0, not 2e+03
    return s[:-2] if s.endswith(".0") else s


def _aliases() -> dict[str, ParamInfo]:
    """Every name a parameter answers to: its field name, its key path and, where no other
    parameter has it, its key's last part (``timeout_s`` for ``host.timeout_s``)."""
    out: dict[str, ParamInfo] = {}
    short: dict[str, list[ParamInfo]] = {}
    for p in PARAMS:
        out[p.name] = out[p.key] = p
        short.setdefault(p.key.split(".", 1)[-1], []).append(p)
    for k, ps in short.items():
        if len(ps) == 1:
            out.setdefault(k, ps[0])
    return out


_ALIASES = _aliases()


def wire_value(x: float) -> float:
    """The value a float32 on the bus stands for: the shortest decimal that reads back as it (the
    firmware applies a set's value that way, firmware_py/paramserver.py), so 8.6 is 8.6, not
    8.600000381469727."""
    return float(f32_text(x)) if math.isfinite(x) else x


def resolve(name: str) -> ParamInfo:
    """The parameter ``name`` names: its field name (``kp_vel_nms_per_m``), its robot-file key path
    (``controller.kp_vel_nms_per_m``, ``host.timeout_s``) or the DBC's upper-case name.
    :class:`ValueError` with the nearest names otherwise."""
    p = _ALIASES.get(name.strip().lower())
    if p is not None:
        return p
    n = name.strip().lower()
    names = [p.name for p in PARAMS]
    near = [x for x in names if x.startswith(n)][:3]  # a short name: kp_vel for kp_vel_nms_per_m
    near += [x for x in difflib.get_close_matches(n, names, n=3, cutoff=0.6) if x not in near][: 3 - len(near)]
    hint = f" (did you mean {', '.join(near)}?)" if near else " (twip tune list shows them)"
    raise ValueError(f"unknown parameter {name!r}{hint}")


@dataclass(frozen=True)
class FwParamsCounters:
    """One FwParams frame: sets applied, requests refused, requests dropped by the rate limit
    (each rolling mod 2^16), and the firmware's table CRC."""

    changes: int
    refused: int
    dropped: int
    table_crc: int

    def as_dict(self) -> dict:
        return {"changes": self.changes, "refused": self.refused, "dropped": self.dropped, "table_crc": self.table_crc}


@dataclass(frozen=True)
class Reply:
    """The firmware's answer to one request: ``info`` the parameter (None: an id the table does not
    have), ``result`` (:class:`ParamResult`), ``value`` in force (after a refusal: unchanged),
    ``requested`` (a SET's value), ``tries`` (frames sent for it), ``latency_s`` (first send to
    answer)."""

    op: int
    info: ParamInfo | None
    id: int
    seq: int
    result: int
    value: float
    requested: float | None = None
    tries: int = 1
    latency_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.result in _OK_RESULTS

    @property
    def result_name(self) -> str:
        return result_name(self.result)

    @property
    def name(self) -> str:
        return self.info.name if self.info is not None else f"id {self.id}"

    def value_text(self) -> str:
        v = f32_text(self.value)
        if self.info is not None and self.info.integer and math.isfinite(self.value):
            v = f"{int(round(self.value))}"
        unit = self.info.unit if self.info is not None and self.info.unit else ""
        return f"{v} {unit}".rstrip()

    def why(self) -> str:
        """Why a refusal: the rule it met, in the parameter's unit (empty for OK / APPLIED)."""
        r, p = self.result, self.info
        if r == ParamResult.OUT_OF_RANGE and p is not None:
            lo = "-inf" if p.lo is None else f32_text(p.lo)
            hi = "inf" if p.hi is None else f32_text(p.hi)
            whole = ", a whole number" if p.integer else ""
            return f"range {lo}..{hi} {p.unit}{whole}".rstrip()
        if r == ParamResult.STEP_TOO_LARGE and p is not None:
            return f"while balancing one change is at most {f32_text(max_step(p, self.value))} {p.unit}".rstrip()
        if r == ParamResult.NOT_ALLOWED_IN_STATE:
            return "a safety limit: set it while the robot is not balancing"
        if r == ParamResult.RESTART_REQUIRED:
            return "read at start-up: edit the robot file and restart twip-fw"
        if r == ParamResult.UNKNOWN:
            return "the firmware has no parameter with this id"
        if r == ParamResult.E2E_REJECTED:
            return "the firmware's E2E check refused the frame (CRC or alive counter)"
        if r == ParamResult.BUSY:
            return "the firmware's request rate limit: try again"
        return ""

    def line(self) -> str:
        """One line: ``kp_vel_nms_per_m = 8 N m s/m APPLIED`` or, refused, ``... = 7.2502 N m s/m
        OUT_OF_RANGE (asked 2000: range 0..1000 N m s/m)``."""
        out = f"{self.name} = {self.value_text()} {self.result_name}"
        why = self.why()
        if self.requested is not None and not self.ok:
            asked = f"asked {f32_text(self.requested)}"
            out += f" ({asked}: {why})" if why else f" ({asked})"
        elif why:
            out += f" ({why})"
        return out

    def as_dict(self) -> dict:
        p = self.info
        d: dict[str, Any] = {
            "name": self.name,
            "id": self.id,
            "key": None if p is None else p.key,
            "value": self.value,
            "unit": None if p is None else p.unit,
            "result": self.result_name,
            "seq": self.seq,
            "tries": self.tries,
            "latency_ms": round(self.latency_s * 1e3, 3),
        }
        if self.requested is not None:
            d["requested"] = self.requested
        if p is not None:
            d.update(lo=p.lo, hi=p.hi, change=p.change)
        return d


class TuneClient:
    """Requests to the firmware on ``bus`` (a python-can bus or a :class:`hal.bus.NodeBus`; the
    client owns it: :meth:`close` shuts it down). Use as a context manager, or :meth:`start` and
    :meth:`close`."""

    def __init__(
        self,
        bus: Any,
        timeout_s: float = TIMEOUT_S,
        retries: int = RETRIES,
        codecs: CodecSet | None = None,
        seq0: int | None = None,
    ) -> None:
        if not timeout_s > 0.0:
            raise ValueError(f"timeout: must be > 0 s, got {timeout_s}")
        if not 0 <= retries <= 10:
            raise ValueError(f"retries: must be in 0..10, got {retries}")
        codecs = codecs or CodecSet(default_database())
        self.bus = bus
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self._tx = ParamReqTx(codecs)
        self._tx.seq = (os.getpid() * 7 + int(time.monotonic_ns() // 1000)) & 0xFF if seq0 is None else seq0 & 0xFF
        self._rx = ParamAnsRx(codecs)
        self._fwp = codecs["FwParams"]
        self.req_id = int(codecs["ParamReq"].frame_id)
        self.ans_id = self._rx.frame_id
        self.fwp_id = int(self._fwp.frame_id)
        self.listeners: list[Callable[[ParamAnswer], None]] = []
        self.fw: FwParamsCounters | None = None
        self.fw_t: float | None = None
        self.sent = 0
        self.bad_answers = 0  # ParamAns frames that failed their E2E check
        self._cond = threading.Condition()
        self._pending: tuple[int, int] | None = None  # (seq, id) awaited
        self._match: ParamAnswer | None = None
        self._req_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- life ------------------------------------------------------------------------------
    def start(self) -> TuneClient:
        if self._thread is None:
            self._thread = threading.Thread(target=self._read, name="tune-rx", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
            self._thread = None
        self.bus.shutdown()

    def __enter__(self) -> TuneClient:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the receive side ------------------------------------------------------------------
    def _read(self) -> None:
        recv = self.bus.recv
        while not self._stop.is_set():
            try:
                m = recv(0.1)
            except Exception:  # noqa: BLE001 - a bus closed under us ends the reader, not the process
                if self._stop.is_set():
                    return
                raise
            if m is None:
                continue
            fid = m.arbitration_id
            if fid == self.ans_id:
                ans = self._rx.check(m.data)
                if not ans.valid:
                    self.bad_answers += 1
                    continue
                with self._cond:
                    if self._pending == (ans.seq, ans.id):
                        self._match = ans
                        self._cond.notify_all()
                for cb in list(self.listeners):
                    cb(ans)
            elif fid == self.fwp_id and len(m.data) == 8:
                changes, refused, dropped, crc = (int(x) for x in self._fwp.decode(m.data))
                with self._cond:
                    self.fw = FwParamsCounters(changes, refused, dropped, crc)
                    self.fw_t = time.monotonic()
                    self._cond.notify_all()

    def wait_fw(self, wait_s: float) -> FwParamsCounters | None:
        """The next FwParams frame heard within ``wait_s`` (None: none)."""
        t_end = time.monotonic() + wait_s
        with self._cond:
            t0 = self.fw_t
            while self.fw_t == t0:
                left = t_end - time.monotonic()
                if left <= 0.0:
                    return None
                self._cond.wait(left)
            return self.fw

    # -- the handshake ---------------------------------------------------------------------
    def connect(self, wait_s: float = CONNECT_WAIT_S) -> FwParamsCounters:
        """Wait for the firmware's FwParams, check its table, open with a GET (the handshake)."""
        fw = self.wait_fw(wait_s)
        if fw is None:
            raise NoAnswer(
                f"no FwParams from the firmware within {wait_s:g} s: is twip-fw running on this bus "
                f"({getattr(self.bus, 'channel_info', '') or 'see --interface, --channel'})?"
            )
        if fw.table_crc != TABLE_CRC:
            raise TableMismatch(
                f"the firmware's parameter table (CRC 0x{fw.table_crc:04X}) is not this host's (0x{TABLE_CRC:04X}): "
                "another version of twip runs on the robot; install the same version on both"
            )
        self.request(ParamOp.GET, PARAMS[0].id)
        return fw

    # -- requests --------------------------------------------------------------------------
    def request(self, op: int, param_id: int, value: float = 0.0) -> Reply:
        """Send one request, wait for its answer (retries, above); :class:`NoAnswer` when none came."""
        with self._req_lock:
            seq = self._tx.seq
            self._tx.seq = (seq + 1) & 0xFF
            tries = 0
            e2e_resent = False
            t0 = time.monotonic()
            budget = 1 + self.retries
            while budget > 0:
                budget -= 1
                ans = self._send_wait(op, param_id, value, seq)
                tries += 1
                if ans is None:
                    continue  # lost (the request or its answer): the same request again
                if ans.result == ParamResult.E2E_REJECTED and not e2e_resent:
                    e2e_resent = True  # the checker resynchronised on it (the handshake): once more
                    budget += 1
                    continue
                if ans.result == ParamResult.BUSY and budget > 0:
                    time.sleep(BUSY_PAUSE_S)
                    continue
                info = PARAMS[ans.id] if 0 <= ans.id < len(PARAMS) else None
                return Reply(
                    int(op),
                    info,
                    ans.id,
                    seq,
                    ans.result,
                    wire_value(ans.value),
                    value if op == ParamOp.SET else None,
                    tries,
                    time.monotonic() - t0,
                )
        what = ParamOp(op).name
        raise NoAnswer(
            f"no answer from the firmware to {what} {_id_name(param_id)} after {tries} tries "
            f"({self.timeout_s:g} s each)"
        )

    def _send_wait(self, op: int, param_id: int, value: float, seq: int) -> ParamAnswer | None:
        msg = self._tx.encode(op, param_id, value, seq)
        with self._cond:
            self._pending = (seq, int(param_id) & 0xFF)
            self._match = None
        self.bus.send(msg)
        self.sent += 1
        t_end = time.monotonic() + self.timeout_s
        with self._cond:
            while self._match is None:
                left = t_end - time.monotonic()
                if left <= 0.0:
                    break
                self._cond.wait(left)
            ans, self._match, self._pending = self._match, None, None
        return ans

    def get(self, p: ParamInfo) -> Reply:
        return self.request(ParamOp.GET, p.id)

    def set(self, p: ParamInfo, value: float) -> Reply:
        """SET ``p`` to ``value`` (its unit). :class:`ValueError` for a value no float32 holds."""
        v = float(value)
        if not math.isfinite(v) or abs(v) > _F32_MAX:
            raise ValueError(f"{p.name}: not a finite number a float32 holds: {value!r}")
        return self.request(ParamOp.SET, p.id, v)

    def list(self) -> list[Reply]:
        """Every parameter with its value in force (LIST by index until END_OF_LIST)."""
        out: list[Reply] = []
        for i in range(256):
            r = self.request(ParamOp.LIST, i)
            if r.result == ParamResult.END_OF_LIST:
                break
            out.append(r)
        return out


def _id_name(param_id: int) -> str:
    return PARAMS[param_id].name if 0 <= param_id < len(PARAMS) else f"id {param_id}"


def open_client(bus_kwargs: dict, timeout_s: float = TIMEOUT_S, retries: int = RETRIES) -> TuneClient:
    """A started :class:`TuneClient` on the bus of ``bus_kwargs`` (a robot file's
    ``[bus]``, ``BusSection.kwargs()``, with the command's options over it): a node that sends
    ParamReq and reads ParamAns and FwParams, everything else dropped in the kernel where the
    transport can (the control loop's thousands of frames a second never reach this process).
    :class:`hal.bus.BusOpenError` when the bus cannot be opened."""
    from hal.bus import open_node_bus

    db = default_database()
    ids = {m.name: m.frame_id for m in db.messages}
    read = {ids["ParamAns"], ids["FwParams"]}
    own = {ids["ParamReq"]}
    kw = dict(bus_kwargs)
    if (kw.get("interface") or "") == "udp_multicast":
        kw.setdefault("hop_limit", 0)  # kept on this host, as every twip program does
    bus = open_node_bus(None, own, ignore_ids=set(ids.values()) - read - own, read_ids=read, **kw)
    return TuneClient(bus, timeout_s, retries).start()
