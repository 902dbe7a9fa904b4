"""Decoding Foxglove messages in tests: protobuf from the schema's FileDescriptorSet, JSON."""

from __future__ import annotations

import json
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory


class Decoders:
    """Decode a message given its schema (name, encoding, data) and message encoding."""

    def __init__(self) -> None:
        self._classes: dict[tuple[str, bytes], Any] = {}

    def message_class(self, name: str, data: bytes) -> Any:
        key = (name, data)
        cls = self._classes.get(key)
        if cls is None:
            fds = descriptor_pb2.FileDescriptorSet.FromString(data)
            pool = descriptor_pool.DescriptorPool()
            for fd in fds.file:
                pool.Add(fd)
            cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
            self._classes[key] = cls
        return cls

    def decode(
        self, schema_name: str, schema_encoding: str, schema_data: bytes, encoding: str, data: bytes
    ) -> Any:
        if encoding == "protobuf":
            assert schema_encoding == "protobuf", schema_encoding
            return self.message_class(schema_name, schema_data).FromString(data)
        if encoding == "json":
            return json.loads(data)
        raise AssertionError(f"unexpected message encoding {encoding!r}")
