"""The viewer tests use the transport tests' context and server fixtures."""

from tests.transport.conftest import ctx, server_factory  # noqa: F401
