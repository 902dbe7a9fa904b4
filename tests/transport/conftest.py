"""Fixtures of the transport tests: a context, configs on 127.0.0.1 wildcard ports, a server
running its asyncio loop in a thread (the daemon's role), and a wait helper."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
import zmq

from carslam.config import build
from carslam.transport.client import StreamClient
from carslam.transport.config import TransportConfig
from carslam.transport.schema import TeleopCommand
from carslam.transport.server import CommandServer, SnapshotProvider


def make_config(**values: Any) -> TransportConfig:
    values.setdefault("pub_endpoint", "tcp://127.0.0.1:*")
    values.setdefault("router_endpoint", "tcp://127.0.0.1:*")
    return build(TransportConfig, values, "transport")


def wait_for(
    cond: Callable[[], bool], timeout_s: float = 5.0, step: Callable[[], Any] | None = None
) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if step is not None:
            step()
        if cond():
            return True
        time.sleep(0.005)
    return cond()


def grid_of(client: StreamClient) -> npt.NDArray[np.int8]:
    """The client's assembled grid (which must exist)."""
    state = client.map.state
    assert state is not None, "no map assembled yet"
    return state.grid


class ServerThread:
    """Runs ``async for cmd in CommandServer(...)`` in a thread, collecting the commands."""

    def __init__(
        self, ctx: zmq.Context[Any], config: TransportConfig, provider: SnapshotProvider | None
    ) -> None:
        self.commands: list[TeleopCommand] = []
        self.server = CommandServer(ctx, config, provider)
        self.endpoint = self.server.endpoint
        self._loop = asyncio.new_event_loop()
        self._task: asyncio.Task[None] | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._started = threading.Event()
        self._thread.start()
        self._started.wait(5)

    async def _collect(self) -> None:
        async for cmd in self.server:
            self.commands.append(cmd)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._task = self._loop.create_task(self._collect())
        self._loop.call_soon(self._started.set)
        try:
            self._loop.run_until_complete(self._task)
        except asyncio.CancelledError:
            pass
        finally:
            self.server.close()
            self._loop.close()

    def stop(self) -> None:
        if self._task is not None:
            self._loop.call_soon_threadsafe(self._task.cancel)
        self._thread.join(5)


@pytest.fixture
def ctx() -> Iterator[zmq.Context[Any]]:
    context: zmq.Context[Any] = zmq.Context()
    yield context
    context.destroy(linger=0)


@pytest.fixture
def server_factory(ctx: zmq.Context[Any]) -> Iterator[Callable[..., ServerThread]]:
    started: list[ServerThread] = []

    def start(config: TransportConfig, provider: SnapshotProvider | None = None) -> ServerThread:
        st = ServerThread(ctx, config, provider)
        started.append(st)
        return st

    yield start
    for st in started:
        st.stop()
