"""A stand-in for the firmware's parameter server on a virtual bus, for the tests of the host's side
(tests/test_tune.py, tests/test_tune_foxglove.py): the rules in short, not the firmware's own code
(firmware_py's server is tested on its own and against this side in tests/test_tune_bus.py)."""

from __future__ import annotations

import threading
import time

import can

from hal.codec import CodecSet
from hal.dbc import default_database
from hal.e2e import VALID, E2EChecker, E2EProtector
from hal.param_table import PARAMS, TABLE_CRC, by_name
from hal.protocol_enums import ParamOp, ParamResult

CODECS = CodecSet(default_database())
REQ, ANS, FWP = CODECS["ParamReq"], CODECS["ParamAns"], CODECS["FwParams"]


class FakeFirmware:
    """The firmware's parameter server in short, on a virtual bus: the E2E check of ParamReq, the
    range, the state rule (``balancing``: safety limits refused), restart parameters refused, LIST,
    and FwParams every 20 ms with ``table_crc``. ``drop_requests`` / ``drop_answers``: that many
    requests not seen / seen and acted on but not answered (a lost frame)."""

    def __init__(self, channel: str, table_crc: int = TABLE_CRC, balancing: bool = False, values=None) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.table_crc = table_crc
        self.balancing = balancing
        self.values = {p.id: float(p.default) for p in PARAMS}
        if values:
            self.values.update({by_name(k).id: float(v) for k, v in values.items()})
        self.chk = E2EChecker(REQ)
        self.prot = E2EProtector(ANS)
        self.drop_requests = 0
        self.drop_answers = 0
        self.requests: list[tuple] = []  # (e2e status, op, id, seq, value) of every request seen
        self.changes = self.refused = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join(2.0)
        self.bus.shutdown()

    def _answer(self, result, pid, seq, value) -> bool:
        if self.drop_answers:
            self.drop_answers -= 1
            return False
        m = ANS.encode(0, 0, int(result), pid, seq, value)
        self.prot.protect(m.data)
        self.bus.send(m)
        if result not in (ParamResult.OK, ParamResult.APPLIED, ParamResult.END_OF_LIST):
            self.refused += 1
        return True

    def _handle(self, data) -> None:
        st = self.chk.check(data)
        _crc, _alive, op, pid, seq, value = REQ.decode(data)
        op, pid, seq, value = int(op), int(pid), int(seq), float(value)
        self.requests.append((st, op, pid, seq, value))
        if st not in VALID:
            self._answer(ParamResult.E2E_REJECTED, pid, seq, self.values.get(pid, 0.0))
            return
        if op == ParamOp.LIST:
            if pid >= len(PARAMS):
                self._answer(ParamResult.END_OF_LIST, pid, seq, float(len(PARAMS)))
            else:
                self._answer(ParamResult.OK, pid, seq, self.values[pid])
            return
        if pid >= len(PARAMS) or op not in (ParamOp.GET, ParamOp.SET):
            self._answer(ParamResult.UNKNOWN, pid, seq, 0.0)
            return
        p = PARAMS[pid]
        if op == ParamOp.GET:
            self._answer(ParamResult.OK, pid, seq, self.values[pid])
            return
        if p.change == "restart":
            res = ParamResult.RESTART_REQUIRED
        elif (p.lo is not None and value < p.lo) or (p.hi is not None and value > p.hi):
            res = ParamResult.OUT_OF_RANGE
        elif p.change == "safety" and self.balancing:
            res = ParamResult.NOT_ALLOWED_IN_STATE
        else:
            res = ParamResult.APPLIED
            if value != self.values[pid]:
                self.changes += 1
            self.values[pid] = value
        self._answer(res, pid, seq, self.values[pid])

    def _run(self) -> None:
        next_fwp = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_fwp:
                next_fwp = now + 0.02
                self.bus.send(FWP.encode(self.changes, self.refused, 0, self.table_crc))
            m = self.bus.recv(0.005)
            if m is None or m.arbitration_id != REQ.frame_id:
                continue
            if self.drop_requests:
                self.drop_requests -= 1
                self.requests.append(("dropped",))
                continue
            self._handle(m.data)

    def sets(self) -> list[tuple]:
        return [r for r in self.requests if len(r) > 1 and r[1] == ParamOp.SET]
