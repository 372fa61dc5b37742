"""A minimal Foxglove WebSocket client (the ``websockets`` package, a test dependency) for the
tests and measurements of twip host's Foxglove input and twip live --tune's parameters: advertise
the teleop topic, publish Twist messages, call the services, get and set parameters. What the
Foxglove app's Teleop, Call Service and Parameters panels do, on the protocol of
https://github.com/foxglove/ws-protocol (client publish op 0x01, service call 0x02, service
response 0x03; getParameters / setParameters answered by parameterValues with the request's id;
status messages)."""

from __future__ import annotations

import asyncio
import json
import struct
import time

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


class FoxgloveClient:
    def __init__(self, url: str, wait_services: bool = True) -> None:
        self.url = url
        self.wait_services = wait_services
        self.ws = None
        self.server_info: dict | None = None
        self.services: dict[str, int] = {}
        self.parameter_values: dict[str, list] = {}  # request id -> the parameters answered
        self.parameter_updates: list[dict] = []  # parameterValues without an id (subscriptions)
        self.statuses: list[dict] = []
        self.chan = 1
        self._call = 0
        self.answers: dict[int, dict] = {}
        self.status: list[dict] = []
        self._reader = None

    async def __aenter__(self):
        import websockets

        self.ws = await websockets.connect(self.url, subprotocols=SUBPROTOCOLS, max_size=None)
        t_end = time.monotonic() + 10.0
        while (self.server_info is None or (self.wait_services and not self.services)) and time.monotonic() < t_end:
            await self._read_one(0.5)
        self._reader = asyncio.create_task(self._read_loop())
        return self

    async def __aexit__(self, *exc):
        if self._reader is not None:
            self._reader.cancel()
        await self.ws.close()

    async def _read_one(self, timeout: float) -> None:
        try:
            m = await asyncio.wait_for(self.ws.recv(), timeout)
        except asyncio.TimeoutError:
            return
        if isinstance(m, str):
            o = json.loads(m)
            op = o.get("op")
            if op == "serverInfo":
                self.server_info = o
            elif op == "advertiseServices":
                for s in o["services"]:
                    self.services[s["name"]] = s["id"]
            elif op == "parameterValues":
                if o.get("id") is not None:
                    self.parameter_values[str(o["id"])] = o.get("parameters", [])
                else:
                    self.parameter_updates.append(o)
            elif op == "status":
                self.statuses.append(o)
            return
        if m[0] == 3:  # service call response
            _sid, call_id, n = struct.unpack_from("<III", m, 1)
            self.answers[call_id] = json.loads(m[13 + n :] or b"{}")

    async def _read_loop(self) -> None:
        while True:
            await self._read_one(1.0)

    async def advertise(self, topic: str = "/cmd_vel") -> None:
        ch = {"id": self.chan, "topic": topic, "encoding": "json", "schemaName": "geometry_msgs/Twist"}
        await self.ws.send(json.dumps({"op": "advertise", "channels": [ch]}))

    async def twist(self, vx: float, wz: float) -> None:
        payload = json.dumps({"linear": {"x": vx, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": wz}})
        await self.ws.send(struct.pack("<BI", 1, self.chan) + payload.encode())

    async def call(self, name: str, request: dict | None = None, wait_s: float = 5.0) -> dict | None:
        """Call a service; its answer (None if none came within ``wait_s``)."""
        self._call += 1
        cid = self._call
        enc = b"json"
        body = json.dumps(request or {}).encode()
        await self.ws.send(struct.pack("<BIII", 2, self.services[name], cid, len(enc)) + enc + body)
        t_end = time.monotonic() + wait_s
        while cid not in self.answers and time.monotonic() < t_end:
            await asyncio.sleep(0.005)
        return self.answers.get(cid)

    async def _parameters(self, msg: dict, wait_s: float) -> list | None:
        self._call += 1
        rid = f"twip-{self._call}"
        await self.ws.send(json.dumps({**msg, "id": rid}))
        t_end = time.monotonic() + wait_s
        while rid not in self.parameter_values and time.monotonic() < t_end:
            await asyncio.sleep(0.005)
        return self.parameter_values.get(rid)

    async def get_parameters(self, names: list[str] | None = None, wait_s: float = 10.0) -> list | None:
        """getParameters (``names`` None: all); the parameters answered (None: no answer in ``wait_s``)."""
        return await self._parameters({"op": "getParameters", "parameterNames": list(names or [])}, wait_s)

    async def set_parameters(self, values: dict[str, float], wait_s: float = 10.0) -> list | None:
        """setParameters of float64 ``values``; the parameters answered (the values in force)."""
        params = [{"name": k, "value": float(v), "type": "float64"} for k, v in values.items()]
        return await self._parameters({"op": "setParameters", "parameters": params}, wait_s)

    async def subscribe_parameters(self, names: list[str]) -> None:
        await self.ws.send(json.dumps({"op": "subscribeParameterUpdates", "parameterNames": list(names)}))
