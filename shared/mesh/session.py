"""Zenoh configuration from the zenoh-python example flags, defined once for every program.

Defaults give a local mesh that needs no router and no multicast: the simulator (the
"hub") listens on `tcp/127.0.0.1:7447`, every other peer connects there and listens on an
ephemeral port, and gossip scouting lets the peers find each other directly. A peer
listens on the address its host reaches the hub from (`listen_endpoint_toward`): loopback
for a hub on this host, the host's own address on the way to a hub on another, so that
the address it gossips is one the other hosts can reach (a router does not relay between
peers that cannot reach each other; shared/mesh/reach.py says when two cannot).
Precedence: explicit flags > `--config FILE` > `ZENOH_CONFIG` > these defaults.

`--secure DIR` (the secrets of `wheelmesh secure init DIR`) makes a secure mesh instead:
mutual TLS with the role's own certificate, every service a client of the hub (the sim's
router, or `wheelmesh router`), which enforces the access-control rules of
shared/mesh/access_control.py on what each role may do.
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import json
import logging
import os
import random
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import zenoh
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization

from shared.mesh.access_control import ROLES, access_control
from shared.mesh.reach import watch_reach

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_SECURE_ENDPOINT = "tls/127.0.0.1:7447"
CA_CERTIFICATE = "ca.pem"
EPHEMERAL_LOOPBACK = "tcp/127.0.0.1:0"
MODES = ("peer", "client", "router")
CLIENT_CONNECT_TIMEOUT_MS = 30_000
OPEN_WAIT_ON_STOP_S = 0.5  # a stop while zenoh.open runs waits this long for it to end (a peer's: ms)
log = logging.getLogger("wheelmesh.session")


class ZenohConfigError(ValueError):
    """The Zenoh flags or config file cannot be used; the message says why."""


class Interrupted(Exception):
    """The process was asked to stop (SIGINT/SIGTERM) while it waited: not a failure.
    `thread_in_zenoh`: a thread is still inside a Zenoh call that cannot be interrupted
    (the process must end without tearing it down: services/cli.py)."""

    def __init__(self, message: str, *, thread_in_zenoh: bool = False):
        super().__init__(message)
        self.thread_in_zenoh = thread_in_zenoh


def add_zenoh_arguments(parser: argparse.ArgumentParser, *, mode_flag: bool = True) -> None:
    """The zenoh-python example flags. `--zenoh-mode` always works; `-m/--mode` too unless
    the command uses `--mode` for itself (the controller's open/closed loop)."""
    group = parser.add_argument_group("zenoh")
    names = ("--zenoh-mode", "--mode", "-m") if mode_flag else ("--zenoh-mode",)
    group.add_argument(*names, dest="mode", choices=MODES,
                       help="session mode (default: peer; router for the simulator, the others' hub)")
    group.add_argument(
        "--connect", "-e", action="append", default=None, metavar="ENDPOINT",
        help=f"endpoint to connect to, repeatable (default for services: {DEFAULT_ENDPOINT})",
    )
    group.add_argument(
        "--listen", "-l", action="append", default=None, metavar="ENDPOINT",
        help="endpoint to listen on, repeatable",
    )
    group.add_argument(
        "--config", "-c", metavar="FILE", default=None,
        help="a Zenoh JSON5 config file (default: $ZENOH_CONFIG if set)",
    )
    group.add_argument(
        "--multicast-scouting", action="store_true",
        help="turn multicast scouting on (it is off by default)",
    )
    group.add_argument(
        "--secure", metavar="DIR", default=None,
        help="a secure mesh: mutual TLS with this role's certificate from DIR (`wheelmesh secure init DIR`), "
             f"as a client of the hub, which enforces the access rules (default endpoint {DEFAULT_SECURE_ENDPOINT})",
    )


LINK_LEASE_MS = 3000
AUTOCONNECT_STRATEGY = {"peer": {"to_router": "always", "to_peer": "greater-zid"}}


def build_config(
    *,
    mode: str | None = None,
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    config_file: str | None = None,
    multicast_scouting: bool = False,
    hub: bool = False,
    secure: str | None = None,
    role: str | None = None,
) -> zenoh.Config:
    """A `zenoh.Config`. `hub=True` is the process the others connect to by default;
    `secure` a secrets directory, `role` whose certificate this session presents."""
    if secure is not None:
        return _secure_config(secure, role, mode=mode, connect=connect, listen=listen, config_file=config_file,
                              multicast_scouting=multicast_scouting, hub=hub)
    config_file = config_file or os.environ.get("ZENOH_CONFIG") or None
    if config_file:
        try:
            config = zenoh.Config.from_file(config_file)
        except Exception as exc:  # zenoh raises ZError with the parser's message
            raise ZenohConfigError(f"cannot load Zenoh config {config_file}: {exc}") from exc
    else:
        config = zenoh.Config()
        # Defaults only when no file decides the network; a client listens on nothing.
        if connect is None and not hub:
            connect = [DEFAULT_ENDPOINT]
        if listen is None and mode != "client":
            listen = [DEFAULT_ENDPOINT] if hub else [listen_endpoint_toward(connect or [])]
    if hub and not config_file and mode in (None, "router"):
        # Its admin space, read-only, tells each peer which peers the hub links that it
        # does not (shared/mesh/reach.py): a half-mesh across hosts is said, not silent.
        _insert(config, "adminspace", {"enabled": True, "permissions": {"read": True, "write": False}})
    if mode is None and hub and not config_file:
        # The hub routes for peers that are not (yet) linked to each other: without it,
        # what a peer publishes before gossip has linked it to a newcomer is lost.
        mode = "router"
    _insert(config, "mode", mode)
    if mode == "client" and not config_file:
        # A client cannot open without its router: give one started alongside (docker
        # compose) time to come up instead of failing at once.
        _insert(config, "connect/timeout_ms", CLIENT_CONNECT_TIMEOUT_MS)
    if not config_file:
        # A link whose other end stops answering (a host gone, a process stopped) closes
        # after this, well inside the sim's lockstep timeout: a vanished participant's
        # token goes and the barrier drops it instead of failing (Zenoh's default: 10 s).
        _insert(config, "transport/link/tx/lease", LINK_LEASE_MS)
        # Of two peers, only the one with the greater id dials the other. When both may dial,
        # a silent cut can leave one side holding the transport it dialed (an outbound link)
        # while the other, whose lease ran out, dials back with a new session: Zenoh adds that
        # inbound link to the old transport (it counts inbound links only), and the two sides'
        # declarations no longer agree: the mission's marks were answered by the markers'
        # odom/resume queryable, and dropped, for 60 s (docs/deploy.md). With one dialer per
        # pair, a side that still holds the old transport refuses the new link instead, and
        # both start afresh once its lease runs out.
        for scouting in ("gossip", "multicast"):
            _insert(config, f"scouting/{scouting}/autoconnect_strategy", AUTOCONNECT_STRATEGY)
    _insert(config, "connect/endpoints", connect)
    _insert(config, "listen/endpoints", listen)
    if not config_file or multicast_scouting:
        _insert(config, "scouting/multicast/enabled", multicast_scouting)
    return config


def listen_endpoint_toward(connect: list[str]) -> str:
    """An ephemeral TCP endpoint on the address this host reaches the first of `connect`
    from (the kernel's choice of source address; no packet is sent): loopback for a hub
    on this host, this host's own address on the network toward a hub on another."""
    for endpoint in connect:
        host = _endpoint_host(endpoint)
        if host is None:
            continue
        try:
            family, _, _, _, address = socket.getaddrinfo(host, 7447, proto=socket.IPPROTO_UDP)[0]
            with socket.socket(family, socket.SOCK_DGRAM) as probe:
                probe.connect(address[:2])
                source = probe.getsockname()[0]
        except OSError:
            continue  # not resolvable or not routable now: Zenoh will say so when it connects
        return f"tcp/[{source}]:0" if ":" in source else f"tcp/{source}:0"
    return EPHEMERAL_LOOPBACK


def _endpoint_host(endpoint: str) -> str | None:
    """The host of a `proto/host:port` endpoint (`[v6]` unbracketed), None if it has none."""
    _, _, address = endpoint.partition("/")
    address = address.split("#", 1)[0].split("?", 1)[0]
    host, _, port = address.rpartition(":")
    if not host or not port:
        return None
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def config_from_args(args: argparse.Namespace, *, hub: bool = False, role: str | None = None) -> zenoh.Config:
    return build_config(
        mode=args.mode,
        connect=args.connect,
        listen=args.listen,
        config_file=args.config,
        multicast_scouting=args.multicast_scouting,
        hub=hub,
        secure=args.secure,
        role=role,
    )


def secure_settings(secrets: str, role: str, *, hub: bool, listen: list[str] | None = None,
                    connect: list[str] | None = None) -> dict[str, object]:
    """The Zenoh settings (by config path) of `role`'s session in a secure mesh. The hub
    is a router listening on TLS and holding the access rules; everyone else a client."""
    if role not in ROLES:
        raise ZenohConfigError(f"--secure: no role {role!r} (roles: {', '.join(ROLES)})")
    directory = os.path.abspath(secrets)
    key, certificate = (os.path.join(directory, f"{role}.{ext}") for ext in ("key", "pem"))
    settings: dict[str, object] = {
        "mode": "router" if hub else "client",
        "scouting/multicast/enabled": False,
        "transport/link/tls/root_ca_certificate": os.path.join(directory, CA_CERTIFICATE),
        "transport/link/tls/enable_mtls": True,  # the router checks every client's certificate too
        "transport/link/tls/connect_private_key": key,
        "transport/link/tls/connect_certificate": certificate,
        "transport/link/tx/lease": LINK_LEASE_MS,
    }
    if hub:
        settings |= {
            "listen/endpoints": listen or [DEFAULT_SECURE_ENDPOINT],
            "transport/link/tls/listen_private_key": key,
            "transport/link/tls/listen_certificate": certificate,
            "access_control": access_control(),
        }
        if connect:
            settings["connect/endpoints"] = connect
    else:
        settings |= {"connect/endpoints": connect or [DEFAULT_SECURE_ENDPOINT],
                     "connect/timeout_ms": CLIENT_CONNECT_TIMEOUT_MS}
    return settings


def _secure_config(secrets: str, role: str | None, *, mode: str | None, connect: list[str] | None,
                   listen: list[str] | None, config_file: str | None, multicast_scouting: bool,
                   hub: bool) -> zenoh.Config:
    if config_file:
        raise ZenohConfigError("--secure makes its own Zenoh configuration: it cannot go with --config")
    if multicast_scouting or mode == "peer":
        raise ZenohConfigError("--secure: every session is a client of the hub (peers would bypass its access rules)")
    if listen and not hub:
        raise ZenohConfigError("--secure: only the hub listens (its clients would be reachable past its rules)")
    for endpoint in (connect or []) + (listen or []):
        if not endpoint.startswith("tls/"):
            raise ZenohConfigError(f"--secure: endpoint {endpoint!r} is not TLS (e.g. {DEFAULT_SECURE_ENDPOINT})")
    # A hub told to connect (and not to listen) joins a router elsewhere: it is a client too.
    hub = hub and not (connect and not listen)
    settings = secure_settings(secrets, role or "", hub=hub, listen=listen, connect=connect)
    for path in [v for k, v in settings.items() if k.startswith("transport/link/tls/") and isinstance(v, str)]:
        if not os.path.isfile(path):
            raise ZenohConfigError(f"--secure {secrets}: {os.path.basename(path)} is missing "
                                   f"(create the secrets with `wheelmesh secure init {secrets}`)")
    certificate = _check_secrets(settings, secrets)
    for endpoint in settings.get("connect/endpoints", []):
        _check_named(endpoint, certificate, secrets)
    config = zenoh.Config()
    for key, value in settings.items():
        _insert(config, key, value)
    return config


def _check_secrets(settings: dict[str, object], secrets: str) -> x509.Certificate:
    """Every secret this session will present, read before it connects: a cut or foreign
    key would otherwise surface as a connect timeout that names no file. The role's
    certificate, checked against its key and the CA."""
    def read(path: str, what: str, load: Callable[[bytes], object]) -> object:
        try:
            with open(path, "rb") as file:
                return load(file.read())
        except (ValueError, TypeError, OSError) as exc:
            raise ZenohConfigError(f"--secure {secrets}: {os.path.basename(path)} is not {what} ({exc}); make the "
                                   f"secrets again with `wheelmesh secure init`") from exc

    tls = "transport/link/tls/"
    authority = read(str(settings[tls + "root_ca_certificate"]), "a PEM certificate", x509.load_pem_x509_certificate)
    certificate = read(str(settings[tls + "connect_certificate"]), "a PEM certificate", x509.load_pem_x509_certificate)
    key = read(str(settings[tls + "connect_private_key"]), "a PEM private key",
               lambda data: serialization.load_pem_private_key(data, password=None))
    name = os.path.basename(str(settings[tls + "connect_certificate"]))
    if key.public_key().public_numbers() != certificate.public_key().public_numbers():
        raise ZenohConfigError(f"--secure {secrets}: {os.path.basename(str(settings[tls + 'connect_private_key']))} "
                               f"is not the key of {name}")
    try:
        certificate.verify_directly_issued_by(authority)
    except (ValueError, TypeError, InvalidSignature) as exc:
        raise ZenohConfigError(f"--secure {secrets}: {name} was not issued by its {CA_CERTIFICATE}") from exc
    return certificate


def _check_named(endpoint: str, certificate: x509.Certificate, secrets: str) -> None:
    """The hub's certificate must name the host a client connects to, or TLS refuses the
    link (after the client's whole connect timeout, in words that do not say why). Every
    role's certificate names the same hosts (`wheelmesh secure init --host`): this
    session's own tells, at once."""
    host = _endpoint_host(endpoint)
    if host is None:
        return
    host, named = canonical_host(host), certificate_hosts(certificate)
    if not named:
        raise ZenohConfigError(f"--secure {secrets}: its certificates name no host")
    if host not in named:
        raise ZenohConfigError(
            f"--secure {secrets}: its certificates name {', '.join(named)}, not {host} (the hub's host in "
            f"{endpoint}): TLS would refuse the link. Make secrets that name it: `wheelmesh secure init DIR "
            f"--host {host}`, and give every host a copy")


def certificate_hosts(certificate: x509.Certificate) -> list[str]:
    """The host names and addresses a certificate is valid for, addresses in canonical form."""
    try:
        names = certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return []
    return [str(n) for n in names.get_values_for_type(x509.DNSName)] + [
        str(n) for n in names.get_values_for_type(x509.IPAddress)]


def canonical_host(host: str) -> str:
    """An address in its canonical form, as `certificate_hosts` lists it; a name as given."""
    with contextlib.suppress(ValueError):
        return str(ipaddress.ip_address(host))
    return host


def free_port() -> int:
    """A TCP port on loopback that nothing listens on right now, below the kernel's
    ephemeral range: a port the kernel hands out meanwhile (a peer's `:0` listener, an
    outgoing connection) can never be it. One taken from the range itself was, now and
    then, between this call and the listener's bind: a sim's `Address already in use` with
    two meshes starting at once."""
    lowest_ephemeral = _lowest_ephemeral_port()
    for _ in range(FREE_PORT_TRIES if lowest_ephemeral > FREE_PORTS_FROM + 1000 else 0):
        port = _port_picker.randrange(FREE_PORTS_FROM, lowest_ephemeral)
        with socket.socket() as sock:
            try:
                sock.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    with socket.socket() as sock:  # no room below the range, or all of it taken: any free one
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


FREE_PORTS_FROM = 10_000
FREE_PORT_TRIES = 100
_port_picker = random.SystemRandom()  # its own: a seeded `random` (a test's, a noise model's) stays as it was


def _lowest_ephemeral_port() -> int:
    """The first of the ports the kernel picks on its own (Linux's default where unknown)."""
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def open_session(config: zenoh.Config, *, stop: threading.Event | None = None) -> zenoh.Session:
    """`zenoh.open(config)`, on a helper thread: a client waiting for its router blocks
    inside Zenoh (up to its connect timeout) where no signal handler can run, so the
    caller's thread waits instead, and gives up (Interrupted) as soon as `stop` is set.
    A peer session's links are then watched against its hub's (shared/mesh/reach.py)."""
    outcome: dict[str, object] = {}

    def open_it() -> None:
        try:
            outcome["session"] = zenoh.open(config)
        except Exception as exc:
            outcome["error"] = exc

    opener = threading.Thread(target=open_it, name="zenoh-open", daemon=True)
    opener.start()
    while opener.is_alive():
        opener.join(0.05)
        if stop is not None and stop.is_set() and opener.is_alive():
            opener.join(OPEN_WAIT_ON_STOP_S)  # a peer's open ends within it: closed cleanly below
            if "session" in outcome:
                outcome["session"].close()
            raise Interrupted("stopped while opening the Zenoh session", thread_in_zenoh=opener.is_alive())
    if "error" in outcome:
        raise ZenohConfigError(f"cannot open Zenoh session: {outcome['error']}") from outcome["error"]
    session = outcome["session"]
    watch_reach(session, config)
    return session


def wait_for_links_to_settle(
    session: zenoh.Session, *, quiet: float = 0.3, timeout: float = 3.0, first_link_timeout: float = 0.0,
    stop: threading.Event | None = None,
) -> bool:
    """Wait until the session's set of linked peers and routers stops changing (after
    waiting up to `first_link_timeout` for a first link, e.g. to a hub not up yet);
    False if `stop` was set first.

    Gossip links newcomers to each other directly; what is published on a link in the
    moment it comes up can miss subscriptions that are still being declared over it.
    A service waits for this before it announces itself (and is waited for).
    """
    stop = stop or threading.Event()

    def linked() -> set[str]:
        info = session.info
        return {str(z) for z in info.peers_zid()} | {str(z) for z in info.routers_zid()}

    first_deadline = time.monotonic() + first_link_timeout
    if not linked() and first_link_timeout > 0:
        log.info("waiting up to %g s for a first link", first_link_timeout)
    while not linked() and time.monotonic() < first_deadline:
        if stop.wait(0.05):
            return False
    deadline = time.monotonic() + timeout
    last, last_change = linked(), time.monotonic()
    while time.monotonic() - last_change < quiet and time.monotonic() < deadline:
        if stop.wait(0.05):
            return False
        current = linked()
        if current != last:
            last, last_change = current, time.monotonic()
    return True


def _insert(config: zenoh.Config, key: str, value: object) -> None:
    if value is None:
        return
    try:
        config.insert_json5(key, json.dumps(value))
    except Exception as exc:
        raise ZenohConfigError(f"invalid Zenoh setting {key}={value!r}: {exc}") from exc
