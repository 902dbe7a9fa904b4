"""The daemon's bounded queue: one consumer, a full queue drops its *oldest* item (counted)."""

from __future__ import annotations

import asyncio
from collections import deque
from typing import Generic, TypeVar

T = TypeVar("T")


class DropOldestQueue(Generic[T]):
    """A bounded asyncio queue for one consumer; a full queue drops its *oldest* item."""

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError("maxsize must be >= 1")
        self.maxsize = maxsize
        self._items: deque[T] = deque()
        self._event = asyncio.Event()
        self.dropped = 0
        self.put_count = 0

    def put_nowait(self, item: T) -> T | None:
        """Queue ``item``; return the dropped oldest item, if any."""
        dropped = None
        if len(self._items) >= self.maxsize:
            dropped = self._items.popleft()
            self.dropped += 1
        self._items.append(item)
        self.put_count += 1
        self._event.set()
        return dropped

    async def get(self) -> T:
        while not self._items:
            self._event.clear()
            await self._event.wait()
        return self._items.popleft()

    def qsize(self) -> int:
        return len(self._items)

    def drain(self) -> list[T]:
        items = list(self._items)
        self._items.clear()
        return items
