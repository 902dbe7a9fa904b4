"""carslam.transport — the daemon's ZeroMQ streams and their clients (docs/transport.md).

- :mod:`~carslam.transport.schema` — the versioned msgpack wire schema (one frame per message)
- :mod:`~carslam.transport.publisher` — ``StreamPublisher``: PUB topics pose, scan, map, diag, can
- :mod:`~carslam.transport.server` — ``CommandServer``: ROUTER for map snapshots and teleop
- :mod:`~carslam.transport.mapstream` — dirty-tile map deltas and the clone-pattern assembler
- :mod:`~carslam.transport.curve` — CurveZMQ keys, allow-list, the teleop loopback rule
- :mod:`~carslam.transport.client` — ``StreamClient``: what the viewer connects with
- :mod:`~carslam.transport.config` — ``TransportConfig``, the ``[transport]`` section;
  ``free_port_pair()`` for local runs
"""
