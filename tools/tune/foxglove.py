"""The firmware's parameters in Foxglove's Parameters panel: ``twip live --tune``.

foxglove-sdk's WebSocket server with ``Capability.Parameters``: a client's getParameters and
setParameters reach :class:`TuneParameters` (a ``ServerListener``), which turns each into the
requests of ``twip tune`` (:class:`tools.tune.client.TuneClient`: the same frames, E2E, handshake,
retries, and the firmware's rules decide). A parameter is named as in ``twip tune``
(``kp_vel_nms_per_m``) and carried as a float64.

* **get:** each name asked (none: all) is read from the firmware (GET), so the panel shows the
  values in force, not a copy.
* **set:** each parameter is SET; the answer's value in force goes back to the client (after a
  refusal: the unchanged value, so the panel shows what holds), and a refusal is also sent as a
  status message (warning) with ``twip tune``'s line: the result and the rule.
* **changes by others** (a ``twip tune set`` from a terminal): every APPLIED answer heard on the
  bus is published to the clients subscribed to that parameter.
* **who may:** :mod:`tools.foxglove_access`, the rule of ``twip host --input foxglove``: on
  127.0.0.1 every local client; on another address a token is required and a client must call
  ``/tune/login`` (``{"token": "..."}``, the Call Service panel) before its gets and sets are
  served; until then they are refused (a get answers nothing, a set answers the values unchanged),
  nothing is sent on the bus, and the refusal is logged.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from hal.param_table import PARAMS
from hal.paramreq import ParamAnswer
from hal.protocol_enums import ParamResult

from ..foxglove_access import ClientGate
from .client import NoAnswer, TuneClient, TuneError, resolve, wire_value

__all__ = ["TuneParameters", "LOGIN_SERVICE"]

LOGIN_SERVICE = "/tune/login"
_LOG = logging.getLogger("twip.live")


class TuneParameters:
    """The parameters' side of ``twip live``'s server: ``capabilities()``, ``services()`` and the
    listener's callbacks; ``attach(server)`` once it runs (for status messages and publishing)."""

    def __init__(self, client: TuneClient, token: str | None) -> None:
        self.client = client
        self.gate = ClientGate(token, _LOG, LOGIN_SERVICE)
        self.server: Any = None
        self.subscribed: set[str] = set()
        self.cache: dict[str, float] = {}
        self.gets = 0
        self.sets = 0
        self.refused_sets = 0
        self._lock = threading.Lock()
        client.listeners.append(self._heard)

    # -- the server's set-up -----------------------------------------------------------------
    @staticmethod
    def capabilities() -> list:
        from foxglove.websocket import Capability

        return [Capability.Parameters, Capability.Services]

    def services(self) -> list:
        import foxglove
        from foxglove.websocket import MessageSchema, Service, ServiceSchema

        req = MessageSchema(
            encoding="json",
            schema=foxglove.Schema(name="twip.TuneLogin", encoding="jsonschema", data=b'{"type":"object"}'),
        )
        return [
            Service(
                LOGIN_SERVICE,
                schema=ServiceSchema("twip.tune.login", request=req, response=req),
                handler=lambda r: self.gate.login(r.client_id, r.payload),
            )
        ]

    def attach(self, server: Any) -> None:
        self.server = server

    def load(self) -> None:
        """Read every value in force once (LIST): the values a refused set answers with."""
        for r in self.client.list():
            if r.ok and r.info is not None:
                self.cache[r.info.name] = r.value

    # -- the listener's callbacks (foxglove-sdk's threads) -------------------------------------
    def on_get_parameters(self, client: Any, param_names: list[str], request_id: str | None = None) -> list:
        if not self.gate.allowed(client.id, "get parameters"):
            return []
        names = list(param_names) or [p.name for p in PARAMS]
        out = []
        with self._lock:
            for n in names:
                try:
                    p = resolve(n)
                except ValueError:
                    continue
                try:
                    r = self.client.get(p)
                except NoAnswer as exc:
                    self._status(f"{p.name}: {exc}", error=True)
                    break
                self.gets += 1
                if r.ok:
                    self.cache[p.name] = r.value
                    out.append(self._param(p.name, r.value))
        return out

    def on_set_parameters(self, client: Any, parameters: list, request_id: str | None = None) -> list:
        if not self.gate.allowed(client.id, "set parameters"):
            return [self._param(p.name, self.cache[p.name]) for p in parameters if p.name in self.cache]
        out = []
        with self._lock:
            for fp in parameters:
                try:
                    p = resolve(fp.name)
                    value = float(fp.get_value())
                except (ValueError, TypeError):
                    self._status(f"{fp.name}: not a parameter of this firmware, or not a number", error=True)
                    continue
                try:
                    r = self.client.set(p, value)
                except ValueError as exc:
                    self._status(str(exc), error=True)
                    continue
                except TuneError as exc:
                    self._status(f"{p.name}: {exc}", error=True)
                    break
                self.sets += 1
                if not r.ok:
                    self.refused_sets += 1
                    self._status(r.line(), error=False)
                self.cache[p.name] = r.value
                out.append(self._param(p.name, r.value))
        return out

    def on_parameters_subscribe(self, param_names: list[str]) -> None:
        self.subscribed.update(param_names)

    def on_parameters_unsubscribe(self, param_names: list[str]) -> None:
        self.subscribed.difference_update(param_names)

    # -- helpers ---------------------------------------------------------------------------------
    def _heard(self, ans: ParamAnswer) -> None:
        """Every change on the bus (this server's and any other requester's) to its subscribers."""
        if ans.result != ParamResult.APPLIED or not 0 <= ans.id < len(PARAMS):
            return
        name = PARAMS[ans.id].name
        self.cache[name] = ans.value
        srv = self.server
        if srv is not None and name in self.subscribed:
            srv.publish_parameter_values([self._param(name, ans.value)])

    @staticmethod
    def _param(name: str, value: float) -> Any:
        from foxglove import Parameter, ParameterType

        return Parameter(name, value=wire_value(float(value)), type=ParameterType.Float64)

    def _status(self, text: str, error: bool) -> None:
        _LOG.warning("%s", text)
        srv = self.server
        if srv is not None:
            from foxglove.websocket import StatusLevel

            srv.publish_status(text, StatusLevel.Error if error else StatusLevel.Warning)

    def stats(self) -> dict:
        return {
            "gets": self.gets,
            "sets": self.sets,
            "refused_sets": self.refused_sets,
            "refused_clients": len(self.gate.refusals),
        }
