"""The exception tree.  Every error carslam raises on purpose derives from CarslamError."""

from __future__ import annotations


class CarslamError(Exception):
    """Base class of every error carslam raises on purpose."""


class ConfigError(CarslamError, ValueError):
    """A configuration file or value is invalid; the message names the key."""


class InputError(CarslamError, ValueError):
    """An input file (log, recording, world, model) is malformed; the message says where."""


class DatasetMissingError(CarslamError, FileNotFoundError):
    """A real laser log is not where the dataset setting points."""


class TransportError(CarslamError):
    """A ZeroMQ message is malformed, too large or of an unknown schema version."""


class SimulationError(CarslamError):
    """The simulator was asked for something it cannot do (unknown world, effect, drive...)."""


class DaemonError(CarslamError):
    """The daemon cannot start or run (the message says what and where)."""
