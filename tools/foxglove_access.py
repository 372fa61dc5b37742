"""Who may change the robot through a Foxglove WebSocket server: the one rule of ``twip host
--input foxglove`` (teleop, services) and ``twip live --tune`` (parameters).

* A server listens on 127.0.0.1 unless told otherwise; on loopback every local client has control
  (a token given there is still required: the operator asked for one).
* A server on any other address needs a token (:func:`require_token` refuses to start without
  one), and a client gets control only after the login service (``<prefix>/login`` with
  ``{"token": "..."}``, compared in constant time); until then what it asks is refused, and each
  refusal is recorded (:attr:`ClientGate.refusals`) and logged once per client and kind.

From a laptop, forward the port over SSH (docs/deploy.md) rather than binding elsewhere.
"""

from __future__ import annotations

import hmac
import json
import logging
import time

__all__ = ["is_loopback", "require_token", "token_from", "ClientGate", "TOKEN_ENV"]

#: the environment variable a token may come from instead of ``--token``
TOKEN_ENV = "TWIP_HOST_TOKEN"


def is_loopback(addr: str) -> bool:
    """``addr`` reaches this computer only (127.0.0.0/8, ::1, localhost)."""
    import ipaddress

    if addr == "localhost":
        return True
    try:
        return ipaddress.ip_address(addr).is_loopback
    except ValueError:
        return False


def token_from(given: str | None) -> str | None:
    """The token: ``--token``'s value, else the environment's :data:`TOKEN_ENV`, else None."""
    import os

    return given or os.environ.get(TOKEN_ENV) or None


def require_token(bind: str, token: str | None, option: str) -> None:
    """:class:`ValueError` (one line) when a server on ``bind`` would be reachable from the network
    without a token; ``option`` names the command's bind option in the message."""
    if not is_loopback(bind) and not token:
        raise ValueError(
            f"{option} {bind}: a server reachable from the network needs --token (or {TOKEN_ENV}); "
            "or keep 127.0.0.1 and forward the port over SSH (docs/deploy.md)"
        )


class ClientGate:
    """The access rule for one server: ``token`` None (loopback without a token: every client
    allowed) or the secret a client must give to the login service first."""

    def __init__(self, token: str | None, logger: logging.Logger, login_service: str) -> None:
        self.token = token or None
        self.authorized: set[int] = set()
        self.refusals: list[dict] = []
        self._refused_once: set[tuple[int, str]] = set()
        self._log = logger
        self.login_service = login_service

    def allowed(self, client_id: int, what: str) -> bool:
        """May ``client_id`` do ``what``? A refusal is recorded, and logged once per client and kind."""
        if self.token is None or client_id in self.authorized:
            return True
        self.refusals.append({"t": time.time(), "client": client_id, "refused": what})
        if (client_id, what) not in self._refused_once:
            self._refused_once.add((client_id, what))
            self._log.warning(
                "foxglove client %d: %s refused (no token: call %s first)", client_id, what, self.login_service
            )
        return False

    def login(self, client_id: int, payload: bytes | None) -> bytes:
        """The login service's answer to ``payload`` (``{"token": "..."}``), as JSON bytes."""
        try:
            given = str(json.loads(payload or b"{}").get("token", ""))
        except (ValueError, AttributeError):
            given = ""
        if self.token is None or hmac.compare_digest(given.encode(), self.token.encode()):
            self.authorized.add(client_id)
            return json.dumps({"ok": True}).encode()
        self.allowed(client_id, "login with a wrong token")
        return json.dumps({"ok": False, "error": "wrong token"}).encode()
