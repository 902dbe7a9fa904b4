"""A minimal ``foxglove.websocket.v1`` client for the tests (what the Foxglove app speaks).

foxglove-sdk servers negotiate that protocol under its newer subprotocol name
``foxglove.sdk.v1`` (the same messages, renamed); the client offers both names, as the
Foxglove app does, and checks that the server picked one of them.

It reads the server's ``serverInfo`` / ``advertise`` / ``unadvertise`` JSON messages, subscribes
to every advertised channel, and decodes the binary Message Data frames (opcode 0x01:
subscription id u32 LE, log time u64 LE ns, payload) with the advertised schema: protobuf from
its base64 FileDescriptorSet, JSON as is.
"""

from __future__ import annotations

import base64
import json
import struct
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from websockets.sync.client import ClientConnection, connect
from websockets.typing import Subprotocol

from .decode import Decoders

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
OP_MESSAGE_DATA = 0x01


@dataclass
class Received:
    topic: str
    log_time_ns: int
    value: Any
    session: str


@dataclass
class FoxgloveClient:
    url: str
    ws: ClientConnection | None = None
    channels: dict[int, dict[str, Any]] = field(default_factory=dict)
    subscriptions: dict[int, int] = field(default_factory=dict)  # subscription id -> channel
    messages: dict[str, list[Received]] = field(default_factory=lambda: defaultdict(list))
    server_infos: list[dict[str, Any]] = field(default_factory=list)
    statuses: list[dict[str, Any]] = field(default_factory=list)
    decoders: Decoders = field(default_factory=Decoders)
    _next_sub: int = 1
    _cm: Any = None

    def __enter__(self) -> FoxgloveClient:
        self._cm = connect(
            self.url,
            subprotocols=[Subprotocol(p) for p in SUBPROTOCOLS],
            open_timeout=10,
            max_size=None,
        )
        self.ws = self._cm.__enter__()
        assert self.ws.subprotocol in SUBPROTOCOLS
        return self

    def __exit__(self, *exc: object) -> None:
        if self.ws is not None:
            self._cm.__exit__(None, None, None)

    @property
    def session(self) -> str:
        return str(self.server_infos[-1].get("sessionId", "")) if self.server_infos else ""

    def topics(self) -> dict[str, dict[str, Any]]:
        return {c["topic"]: c for c in self.channels.values()}

    def _subscribe(self, channel_ids: list[int]) -> None:
        subs = []
        for cid in channel_ids:
            sid = self._next_sub
            self._next_sub += 1
            self.subscriptions[sid] = cid
            subs.append({"id": sid, "channelId": cid})
        if subs:
            assert self.ws is not None
            self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def _on_text(self, text: str) -> None:
        msg = json.loads(text)
        op = msg.get("op")
        if op == "serverInfo":
            self.server_infos.append(msg)
        elif op == "advertise":
            new = []
            for ch in msg["channels"]:
                self.channels[int(ch["id"])] = ch
                new.append(int(ch["id"]))
            self._subscribe(new)
        elif op == "status":
            self.statuses.append(msg)
        elif op == "unadvertise":
            for cid in msg["channelIds"]:
                self.channels.pop(int(cid), None)

    def _on_binary(self, data: bytes) -> None:
        if data[0] != OP_MESSAGE_DATA:
            return
        sid, log_time = struct.unpack_from("<IQ", data, 1)
        payload = data[13:]
        ch = self.channels.get(self.subscriptions.get(sid, -1))
        if ch is None:
            return
        if ch["encoding"] == "protobuf":
            schema = base64.b64decode(ch["schema"])
        else:
            schema = ch["schema"].encode()
        value = self.decoders.decode(
            ch["schemaName"], ch.get("schemaEncoding", ""), schema, ch["encoding"], payload
        )
        self.messages[ch["topic"]].append(Received(ch["topic"], log_time, value, self.session))

    def pump(self, seconds: float) -> None:
        """Receive for ``seconds``."""
        assert self.ws is not None
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            try:
                data = self.ws.recv(timeout=left)
            except TimeoutError:
                return
            if isinstance(data, str):
                self._on_text(data)
            else:
                self._on_binary(data)

    def pump_until(self, done: Callable[[], bool], timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while not done():
            if time.monotonic() > end:
                return False
            self.pump(0.1)
        return True
