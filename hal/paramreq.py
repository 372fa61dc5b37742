"""The host's side of live tuning: one ParamReq encoder with its E2E protection, and the ParamAns check.

Used by the host's tools (``twip tune``, ``twip live``'s Foxglove parameters) and by the firmware's
tests, so there is one encoding path. The firmware's own side is ``firmware_py/paramserver.py``.

The handshake of a new requester (docs/tune.md): each requester starts its alive counter at 0, and
the firmware's E2E checker of ParamReq still holds the counter of the requester before it; the
first frame is then most likely WRONG_SEQUENCE (or REPEATED) and answered E2E_REJECTED, and the
checker resynchronises on it, so the requester's next frame is OK. A requester therefore opens with
a GET (harmless when refused: :meth:`ParamReqTx.encode` a GET, send it, and send it again after an
E2E_REJECTED answer), and only then sends sets. A gap of more than 15 counter values between two
requests (another requester in between) is the same case.

A ParamAns is E2E-protected by the firmware: :class:`ParamAnsRx` checks it (any counter is accepted
as new data when it differs from the last one: answers may be lost on udp_multicast) and decodes it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from hal.codec import CodecSet
from hal.e2e import VALID, E2EChecker, E2EProtector, E2EStatus
from hal.param_table import PARAMS
from hal.protocol_enums import ParamOp, ParamResult

__all__ = ["ParamReqTx", "ParamAnswer", "ParamAnsRx", "REFUSALS", "result_name"]

#: the results that are a refusal (counted in FwParams_Refused); OK, APPLIED and END_OF_LIST are not
REFUSALS = frozenset(r for r in ParamResult if r not in (ParamResult.OK, ParamResult.APPLIED, ParamResult.END_OF_LIST))


def result_name(result: int) -> str:
    """The DBC's name of a ParamAns_Result value (``"APPLIED"``), or ``"RESULT_<n>"``."""
    try:
        return ParamResult(result).name
    except ValueError:
        return f"RESULT_{result}"


class ParamReqTx:
    """Encodes ``ParamReq`` (Op, Id, Seq, Value) and protects it (CRC, alive counter +1 per frame:
    :class:`hal.e2e.E2EProtector`, starting at ``alive``). ``seq`` of :meth:`encode` defaults to an
    own counter, +1 per request (mod 256)."""

    __slots__ = ("codec", "_tx", "seq")

    def __init__(self, codecs: CodecSet, alive: int = 0) -> None:
        self.codec = codecs["ParamReq"]
        self._tx = E2EProtector(self.codec, alive)
        self.seq = 0

    @property
    def alive(self) -> int:
        """The alive counter the next frame carries."""
        return self._tx.alive

    def encode(self, op: int, param_id: int, value: float = 0.0, seq: int | None = None) -> Any:
        """A protected ParamReq message (the codec's message object, reused: send it before the
        next encode). ``op``: :class:`hal.protocol_enums.ParamOp`; ``param_id``: the table's id (for
        LIST: the index); ``value``: the value to set, in the parameter's unit."""
        if seq is None:
            seq = self.seq
            self.seq = (seq + 1) & 0xFF
        msg = self.codec.encode(0, 0, int(op), int(param_id) & 0xFF, int(seq) & 0xFF, float(value))
        self._tx.protect(msg.data)
        return msg

    def get(self, param_id: int, seq: int | None = None) -> Any:
        return self.encode(ParamOp.GET, param_id, 0.0, seq)

    def set(self, param_id: int, value: float, seq: int | None = None) -> Any:
        return self.encode(ParamOp.SET, param_id, value, seq)

    def list(self, index: int, seq: int | None = None) -> Any:
        return self.encode(ParamOp.LIST, index, 0.0, seq)


@dataclass(frozen=True)
class ParamAnswer:
    """One decoded ParamAns: ``e2e`` its E2E status, ``result`` (:class:`ParamResult`), the
    parameter's ``id`` and ``name`` (None: no such id), the echoed ``seq``, ``value`` in force."""

    e2e: E2EStatus
    result: int
    id: int
    seq: int
    value: float

    @property
    def valid(self) -> bool:
        """The frame passed its E2E check (its CRC, a counter that moved)."""
        return self.e2e in VALID

    @property
    def name(self) -> str | None:
        return PARAMS[self.id].name if 0 <= self.id < len(PARAMS) else None

    @property
    def result_name(self) -> str:
        return result_name(self.result)

    @property
    def refused(self) -> bool:
        return self.result in REFUSALS

    def describe(self) -> str:
        """One line: ``KP_VEL_NMS_PER_M = 8.7 APPLIED (seq 3)``."""
        name = (self.name or f"id {self.id}").upper()
        v = "nan" if math.isnan(self.value) else f"{self.value:.6g}"
        return f"{name} = {v} {self.result_name} (seq {self.seq})"


class ParamAnsRx:
    """Checks (E2E: :class:`hal.e2e.E2EChecker`) and decodes ``ParamAns`` frames. ``max_delta`` 15:
    any counter that moved is accepted (answers may be lost, and another requester's answers move
    the firmware's counter too)."""

    __slots__ = ("codec", "checker")

    def __init__(self, codecs: CodecSet, max_delta: int = 15) -> None:
        self.codec = codecs["ParamAns"]
        self.checker = E2EChecker(self.codec, max_delta)

    @property
    def frame_id(self) -> int:
        return int(self.codec.frame_id)

    def check(self, data: Any) -> ParamAnswer:
        """E2E-check and decode one ParamAns payload (8 bytes). A frame with a wrong CRC or length
        is returned with ``valid`` False and its fields as decoded (zeros for a wrong length)."""
        st = self.checker.check(data)
        if st == E2EStatus.WRONG_LENGTH:
            return ParamAnswer(st, 0, 0, 0, math.nan)
        _crc, _alive, result, pid, seq, value = self.codec.decode(data)
        return ParamAnswer(st, int(result), int(pid), int(seq), float(value))
