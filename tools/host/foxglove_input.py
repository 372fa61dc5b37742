"""The Foxglove input of twip host: a Foxglove WebSocket server (foxglove-sdk) that takes the
Teleop panel's messages and service calls for enable, E-stop and reset, all through the same
host logic, limits and dead-man (:class:`tools.host.node.HostNode`).

* **Teleop:** a client advertises ``TELEOP_TOPIC`` (``/cmd_vel``; the Teleop panel's Topic
  setting) with JSON encoding and publishes geometry_msgs/Twist-shaped messages: ``linear.x``
  (m/s, + forward) and ``angular.z`` (rad/s, + to the left). Each message holds the dead-man for
  ``INPUT_TIMEOUT_S``: the panel publishes at its Publish rate while a button is held (set it to
  10 Hz; its default, 1 Hz, is slower than the timeout), so letting go of the button, or a client
  that stops sending or disconnects, is an input loss (the references ramp to zero).
* **Services** (the Call Service panel, JSON): ``/host/estop``, ``/host/release`` then
  ``/host/confirm`` (release the E-stop), ``/host/enable`` then ``/host/confirm``,
  ``/host/reset``, ``/host/disable``; each answers the host's state. ``/host/login`` takes
  ``{"token": "..."}``.
* **Security:** the rule of :mod:`tools.foxglove_access` (the same as ``twip live --tune``'s): the
  server listens on 127.0.0.1 unless ``--foxglove-bind`` says otherwise, and then needs ``--token``
  (or ``TWIP_HOST_TOKEN``): a client gets control (teleop, services) only after ``/host/login``
  with it; until then its messages and calls are refused, and each refusal is logged (one line per
  client and kind). On 127.0.0.1 without a token every local client has control. From a laptop,
  forward the port over SSH (docs/deploy.md) rather than binding elsewhere.
* **The view:** ``/host/status`` carries :meth:`HostNode.snapshot` 5 times a second (JSON).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any

from ..foxglove_access import ClientGate, is_loopback, require_token  # noqa: F401 - is_loopback re-exported

__all__ = ["FoxgloveInput", "TELEOP_TOPIC", "INPUT_TIMEOUT_S", "SERVICES", "is_loopback"]  # is_loopback: re-exported

TELEOP_TOPIC = "/cmd_vel"
STATUS_TOPIC = "/host/status"
#: a teleop message holds the dead-man this long, in s (the panel at 10 Hz sends every 0.1 s)
INPUT_TIMEOUT_S = 0.5
SERVICES = ("login", "estop", "release", "enable", "confirm", "reset", "disable")
_LOG = logging.getLogger("twip.host")


class FoxgloveInput:
    """The server; ``start()`` returns its port. ``token``: None on loopback (everyone local has
    control), required elsewhere (:class:`ValueError` otherwise)."""

    def __init__(self, node: Any, bind: str = "127.0.0.1", port: int = 8765, token: str | None = None) -> None:
        require_token(bind, token, "--foxglove-bind")
        self.node = node
        self.bind = bind
        self.want_port = int(port)
        self.gate = ClientGate(token, _LOG, "/host/login")
        self.channels: dict[tuple[int, int], str] = {}  # (client, client channel) -> topic
        self.teleop_messages = 0
        self.calls: list[tuple[float, str]] = []  # (time.time(), service) of accepted calls
        self._server = None
        self._status = None
        self._stop = threading.Event()
        self._t: threading.Thread | None = None

    # -- access (tools/foxglove_access.py) -------------------------------------------------
    @property
    def token(self) -> str | None:
        return self.gate.token

    @property
    def refusals(self) -> list[dict]:
        return self.gate.refusals

    def _allowed(self, client_id: int, what: str) -> bool:
        return self.gate.allowed(client_id, what)

    # -- the listener's callbacks (foxglove-sdk's threads) ---------------------------------------
    def on_client_advertise(self, client, channel) -> None:
        self.channels[(client.id, channel.id)] = channel.topic

    def on_client_unadvertise(self, client, client_channel_id: int) -> None:
        self.channels.pop((client.id, client_channel_id), None)

    def on_message_data(self, client, client_channel_id: int, data: bytes) -> None:
        if self.channels.get((client.id, client_channel_id)) != TELEOP_TOPIC:
            return
        if not self._allowed(client.id, "teleop"):
            return
        try:
            msg = json.loads(data)
            vx = float(msg.get("linear", {}).get("x", 0.0))
            wz = float(msg.get("angular", {}).get("z", 0.0))
        except (ValueError, TypeError, AttributeError):
            return
        self.teleop_messages += 1
        self.node.feed(vx, wz, True)  # the logic clamps and ramps; the message holds the dead-man

    # -- services --------------------------------------------------------------------------
    def _handler(self, service: str):
        node = self.node

        def handle(req) -> bytes:
            if service == "login":
                return self.gate.login(req.client_id, req.payload)
            if not self._allowed(req.client_id, f"/host/{service}"):
                return json.dumps({"ok": False, "error": "no control without the token: /host/login"}).encode()
            self.calls.append((time.time(), service))
            node.act(service)
            h = node.snapshot()["host"]
            return json.dumps({"ok": True, "host": {k: h[k] for k in ("estop_latched", "enabled", "pending")}}).encode()

        return handle

    def _services(self) -> list:
        import foxglove
        from foxglove.websocket import MessageSchema, Service, ServiceSchema

        req = MessageSchema(
            encoding="json",
            schema=foxglove.Schema(name="twip.HostRequest", encoding="jsonschema", data=b'{"type":"object"}'),
        )
        return [
            Service(
                f"/host/{s}",
                schema=ServiceSchema(f"twip.host.{s}", request=req, response=req),
                handler=self._handler(s),
            )
            for s in SERVICES
        ]

    # -- life ------------------------------------------------------------------------------
    def start(self) -> int:
        import foxglove
        from foxglove.websocket import Capability

        ctx = foxglove.Context()
        self._status = foxglove.Channel(
            STATUS_TOPIC,
            schema=foxglove.Schema(name="twip.HostStatus", encoding="jsonschema", data=b'{"type":"object"}'),
            message_encoding="json",
            context=ctx,
        )
        self._server = foxglove.start_server(
            name="twip host",
            host=self.bind,
            port=self.want_port,
            capabilities=[Capability.ClientPublish, Capability.Services],
            supported_encodings=["json"],
            server_listener=self,
            services=self._services(),
            context=ctx,
        )
        self._t = threading.Thread(target=self._publish, name="host-foxglove-status", daemon=True)
        self._t.start()
        return int(self._server.port)

    def _publish(self) -> None:
        while not self._stop.wait(0.2):
            ch = self._status
            if ch is not None and ch.has_sinks():
                ch.log(json.dumps(self.node.snapshot(), default=str).encode())

    def stop(self) -> None:
        self._stop.set()
        if self._server is not None:
            self._server.stop()
            self._server = None


def host_layout() -> dict:
    """The Foxglove layout for twip host's server (docs/foxglove-host-layout.json): the Teleop panel
    on /cmd_vel at 10 Hz, a button per service (the E-stop red), /host/status."""
    import foxglove.layouts as fl

    def b(field: str, value: float):
        return fl.TeleopButton(field=field, value=value)

    teleop = fl.TeleopPanel(
        title="drive (hold a button)",
        config=fl.TeleopConfig(
            topic=TELEOP_TOPIC,
            publish_rate=10.0,
            up_button=b("linear-x", 0.5),
            down_button=b("linear-x", -0.5),
            left_button=b("angular-z", 0.5),
            right_button=b("angular-z", -0.5),
            stop_button=b("linear-x", 0.0),
            auto_send_stop_on_release=True,
        ),
    )

    def call(service: str, text: str, color: str | None = None):
        return fl.ServiceCallPanel(
            title=text,
            config=fl.ServiceCallConfig(
                service_name=f"/host/{service}", request_payload="{}", button_text=text, button_color=color
            ),
        )

    buttons = [
        call("estop", "E-STOP", "#d32f2f"),
        call("enable", "enable (then confirm)"),
        call("confirm", "confirm"),
        call("release", "release E-stop (then confirm)"),
        call("reset", "fault reset"),
        call("disable", "disable"),
    ]
    status = fl.RawMessagesPanel(title="host status", config=fl.RawMessagesConfig(topic_path=STATUS_TOPIC))

    def split(direction, *items):
        return fl.SplitContainer(direction=direction, items=[fl.SplitItem(content=x) for x in items])

    content = split("row", split("column", teleop, *buttons), status)
    return json.loads(fl.Layout(content=content).to_json())
