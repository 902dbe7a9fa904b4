"""CurveZMQ for carslam's sockets: key files, the client allow-list, the loopback rule.

CurveZMQ (RFC 26, http://curvezmq.org) authenticates and encrypts a ZeroMQ connection with
Curve25519 key pairs.  The daemon's PUB and ROUTER sockets are CURVE *servers* holding the
server secret key; clients know the server's public key and present their own key pair.  Which
clients may connect is decided by a ZAP handler (RFC 27): pyzmq's ``ThreadAuthenticator``
with a credentials callback that accepts exactly the allow-listed client public keys (Z85 text
from the config plus the ``*.key`` files of a directory, as ``zmq.auth.create_certificates``
writes them) and counts the refusals.  One authenticator serves every socket of a ZeroMQ
context (the ZAP endpoint ``inproc://zeromq.zap.01`` exists once per context), so it is shared
by reference count.

:func:`check_security` is the start-up rule: teleop on an address other than loopback / ipc /
inproc requires CURVE, otherwise the daemon refuses to start and says how to fix it.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import threading
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator
from zmq.utils import z85

from carslam.errors import ConfigError, TransportError
from carslam.transport.config import TransportConfig

log = logging.getLogger(__name__)

Z85_KEY_CHARS = 40
ZAP_BIND_ATTEMPTS = 200


class TransportSecurityError(TransportError, ConfigError):
    """The transport would start in an unsafe configuration, or a key cannot be used."""


def endpoint_host(endpoint: str) -> tuple[str, str]:
    """(transport, host) of a ZeroMQ endpoint, e.g. ("tcp", "127.0.0.1")."""
    scheme, sep, rest = endpoint.partition("://")
    if not sep:
        raise TransportSecurityError(f"endpoint {endpoint!r} has no transport (tcp://, ipc://)")
    if scheme != "tcp":
        return scheme, rest
    host = rest.rsplit(":", 1)[0]
    if ";" in host:  # tcp://source;destination: the destination matters
        host = host.split(";", 1)[1]
    return scheme, host.strip("[]")


def is_loopback(endpoint: str) -> bool:
    """True for ipc/inproc and tcp on 127.0.0.0/8, ::1 or "localhost"; False for *, NICs..."""
    scheme, host = endpoint_host(endpoint)
    if scheme in ("ipc", "inproc"):
        return True
    if scheme != "tcp":
        return False
    if host in ("localhost", "lo"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # "*", an interface name or a host name: reachable from outside


def check_z85_key(key: str, where: str) -> bytes:
    """The 32-byte key of a 40-character Z85 text; TransportSecurityError naming ``where``."""
    text = key.strip()
    if len(text) != Z85_KEY_CHARS:
        raise TransportSecurityError(
            f"{where}: {text[:12]!r}... is not a Z85 public key ({len(text)} characters, "
            f"expected {Z85_KEY_CHARS})"
        )
    try:
        return z85.decode(text.encode("ascii"))
    except (ValueError, KeyError, UnicodeEncodeError, OverflowError):
        raise TransportSecurityError(f"{where}: {text!r} is not valid Z85") from None


def load_public_key(source: str | Path, where: str = "public key") -> bytes:
    """A public key from a Z85 string or a zmq.auth ``.key`` / ``.key_secret`` file (Z85)."""
    text = str(source)
    if len(text) == Z85_KEY_CHARS and not Path(text).exists():
        check_z85_key(text, where)
        return text.encode("ascii")
    path = Path(text)
    try:
        public, _secret = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise TransportSecurityError(f"{where}: cannot read key file {path}: {exc}") from None
    if not public:
        raise TransportSecurityError(f"{where}: {path} holds no public-key")
    check_z85_key(public.decode("ascii"), f"{where} ({path})")
    return bytes(public)


def credential_path(path: str | Path) -> Path:
    """``path``, or its systemd credential: under a unit with ``LoadCredential=NAME:PATH``
    (``DynamicUser=yes`` cannot read a root-only key file), ``$CREDENTIALS_DIRECTORY/NAME``
    where NAME is the file's name (docs/deployment.md)."""
    p = Path(path)
    creds = os.environ.get("CREDENTIALS_DIRECTORY")
    if creds and (Path(creds) / p.name).is_file():
        return Path(creds) / p.name
    return p


def credential_client_keys(directory: Path) -> list[Path]:
    """Client key files a unit loaded with ``LoadCredential=NAME:DIR`` (systemd names each
    file of DIR ``NAME_FILE``), NAME being the directory's name."""
    creds = os.environ.get("CREDENTIALS_DIRECTORY")
    if not creds or not Path(creds).is_dir():
        return []
    return sorted(Path(creds).glob(f"{directory.name}_*.key"))


def load_key_pair(path: str | Path, where: str) -> tuple[bytes, bytes]:
    """(public, secret) Z85 keys from a zmq.auth ``.key_secret`` file (or its credential)."""
    p = credential_path(path)
    try:
        public, secret = zmq.auth.load_certificate(p)
    except (OSError, ValueError) as exc:
        raise TransportSecurityError(f"{where}: cannot read key file {p}: {exc}") from None
    if not secret:
        raise TransportSecurityError(
            f"{where}: {p} holds no secret-key (give the .key_secret file, not the .key file)"
        )
    return bytes(public), bytes(secret)


def allowed_client_keys(config: TransportConfig) -> frozenset[bytes]:
    """Z85 public keys of the allowed clients (config list + directory of ``*.key`` files)."""
    keys = set()
    for i, key in enumerate(config.curve_allowed_client_keys):
        check_z85_key(key, f"transport.curve_allowed_client_keys[{i}]")
        keys.add(key.strip().encode("ascii"))
    if config.curve_allowed_clients_dir:
        directory = Path(config.curve_allowed_clients_dir)
        loaded = credential_client_keys(directory)
        if not loaded and not directory.is_dir():
            raise TransportSecurityError(
                f"transport.curve_allowed_clients_dir = {str(directory)!r} is not a directory"
            )
        for path in loaded or sorted(directory.glob("*.key")):
            keys.add(load_public_key(path, "transport.curve_allowed_clients_dir"))
    return frozenset(keys)


@dataclass(frozen=True)
class ServerSecurity:
    """CURVE server keys and the allow-list of the daemon's sockets."""

    public_key: bytes
    secret_key: bytes
    allowed: frozenset[bytes]

    def apply(self, sock: zmq.Socket[Any]) -> None:
        sock.curve_server = True
        sock.curve_secretkey = self.secret_key
        sock.curve_publickey = self.public_key


def server_security(config: TransportConfig) -> ServerSecurity | None:
    """The CURVE settings of ``config``, or None when CURVE is off; validates the keys."""
    if not config.curve_server_secret_key_file:
        if config.curve_allowed_client_keys or config.curve_allowed_clients_dir:
            raise TransportSecurityError(
                "transport: client keys are allow-listed but curve_server_secret_key_file is "
                "empty; set it (make keys with `carslam viewer --keygen DIR`)"
            )
        return None
    public, secret = load_key_pair(
        config.curve_server_secret_key_file, "transport.curve_server_secret_key_file"
    )
    allowed = allowed_client_keys(config)
    if not allowed:
        raise TransportSecurityError(
            "transport: CURVE is on but no client is allowed: set curve_allowed_client_keys "
            "or curve_allowed_clients_dir"
        )
    return ServerSecurity(public, secret, allowed)


def check_security(config: TransportConfig) -> ServerSecurity | None:
    """Refuse teleop reachable from the network without CURVE; return the CURVE settings."""
    security = server_security(config)
    if security is None:
        if config.teleop_enabled and not is_loopback(config.router_endpoint):
            raise TransportSecurityError(
                f"transport: teleop_enabled = true on the non-loopback address "
                f"{config.router_endpoint!r} requires CURVE: set curve_server_secret_key_file "
                f"and allow-list the clients (keys: `carslam viewer --keygen DIR`), or bind "
                f"router_endpoint to 127.0.0.1, or disable teleop"
            )
        for endpoint in (config.pub_endpoint, config.router_endpoint):
            if not is_loopback(endpoint):
                log.warning("transport: %s is reachable from the network without CURVE", endpoint)
    return security


@dataclass(frozen=True)
class ClientSecurity:
    """CURVE client keys: the server's public key and our own key pair."""

    server_public_key: bytes
    public_key: bytes
    secret_key: bytes

    def apply(self, sock: zmq.Socket[Any]) -> None:
        sock.curve_serverkey = self.server_public_key
        sock.curve_publickey = self.public_key
        sock.curve_secretkey = self.secret_key


def client_security(server_key: str | Path, client_secret_file: str | Path) -> ClientSecurity:
    public, secret = load_key_pair(client_secret_file, "client key")
    return ClientSecurity(load_public_key(server_key, "server key"), public, secret)


def client_security_from_options(
    server_key: str | Path | None, client_key: str | Path | None
) -> ClientSecurity | None:
    """A client command's ``--server-key`` and ``--client-key``: both (CURVE) or neither (None,
    plain TCP); one without the other is an error."""
    if bool(server_key) != bool(client_key):
        raise TransportError("--server-key and --client-key go together (CURVE needs both)")
    if not server_key or not client_key:
        return None
    return client_security(server_key, client_key)


def generate_keys(directory: str | Path, names: Iterable[str]) -> list[tuple[Path, Path]]:
    """Create ``NAME.key`` + ``NAME.key_secret`` pairs in ``directory``; never overwrite."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    out = []
    for name in names:
        for suffix in (".key", ".key_secret"):
            if (d / f"{name}{suffix}").exists():
                raise TransportSecurityError(f"{d / (name + suffix)} exists; not overwriting it")
    for name in names:
        public_file, secret_file = zmq.auth.create_certificates(str(d), name)
        Path(secret_file).chmod(0o600)
        out.append((Path(public_file), Path(secret_file)))
    return out


class _AllowList:
    """ZAP credentials provider: accept exactly the allow-listed keys, count the rest."""

    def __init__(self, allowed: frozenset[bytes], stats: Counter[str]) -> None:
        self.allowed = allowed
        self.stats = stats

    def callback(self, domain: str, key: bytes) -> bool:
        ok = key in self.allowed
        self.stats["curve_allowed" if ok else "curve_denied"] += 1
        n = self.stats["curve_denied"]
        if not ok and n & (n - 1) == 0:  # 1st, 2nd, 4th, 8th... (a handshake storm: few lines)
            log.warning(
                "transport: refused CURVE client %s (not allow-listed; %d refused so far)",
                key.decode(),
                n,
            )
        return ok


def _discard(auth: ThreadAuthenticator) -> None:
    """Close what a failed ``auth.start()`` left open.  pyzmq < 25 binds its control pipe
    first: left as it is, the authenticator's ``__del__`` would block for ever sending
    TERMINATE into a pipe nobody reads, in whichever thread happens to collect it."""
    zap = getattr(auth, "zap_socket", None)
    if zap is not None:
        zap.close(0)
    pipe = auth.__dict__.get("pipe")
    if pipe is not None:
        pipe.close(0)
        auth.pipe = None  # type: ignore[assignment]


class _Registry:
    """One ZAP authenticator per ZeroMQ context, shared by its sockets (reference counted)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._auth: dict[int, tuple[ThreadAuthenticator, frozenset[bytes], int]] = {}
        self.stats: Counter[str] = Counter()

    def acquire(self, ctx: zmq.Context[Any], security: ServerSecurity) -> None:
        key = ctx.underlying
        with self._lock:
            if key in self._auth:
                auth, allowed, n = self._auth[key]
                if allowed != security.allowed:
                    raise TransportSecurityError(
                        "transport: two sockets of one context with different allow-lists"
                    )
                self._auth[key] = (auth, allowed, n + 1)
                return
            auth = self._start(zmq.Context.shadow(key))
            auth.configure_curve_callback(
                "*", credentials_provider=_AllowList(security.allowed, self.stats)
            )
            self._auth[key] = (auth, security.allowed, 1)

    @staticmethod
    def _start(ctx: zmq.Context[Any]) -> ThreadAuthenticator:
        # a ZAP socket closed just before is unbound asynchronously by libzmq: retry briefly
        for attempt in range(ZAP_BIND_ATTEMPTS):
            auth = ThreadAuthenticator(ctx)
            try:
                auth.start()
                return auth
            except (zmq.ZMQError, RuntimeError) as exc:
                _discard(auth)
                # pyzmq < 25 binds the ZAP socket in the authenticator's thread: a taken
                # endpoint is then "Authenticator thread failed to start" after 10 s
                retry = isinstance(exc, zmq.ZMQError) and exc.errno == zmq.EADDRINUSE
                if not retry or attempt == ZAP_BIND_ATTEMPTS - 1:
                    raise TransportSecurityError(
                        f"transport: cannot start the CURVE authenticator: {exc}"
                    ) from None
                time.sleep(0.01)
        raise AssertionError("unreachable")

    def release(self, ctx: zmq.Context[Any]) -> None:
        key = ctx.underlying
        with self._lock:
            if key not in self._auth:
                return
            auth, allowed, n = self._auth[key]
            if n > 1:
                self._auth[key] = (auth, allowed, n - 1)
                return
            del self._auth[key]
        auth.stop()


#: the authenticators of this process (see :class:`_Registry`)
AUTHENTICATORS = _Registry()
