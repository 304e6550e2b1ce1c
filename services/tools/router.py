"""`wheelmesh router`: a Zenoh router in a zenoh-python session, for multi-machine meshes.

Services then run in client mode against it (`--zenoh-mode client --connect
tcp/<router>:7447`), as docker-compose.yml does. For a mesh that starts itself (compose's
`up` on a fresh clone) the router prepares what the others need before it listens:
`--make-secrets` writes the secrets into its `--secure DIR` when they are missing (the CA's
key used and forgotten: no container ever holds it), and started as root, `--run-as
UID:GID` hands DIR and every `--hand-over DIR` to that user and drops to it before any
session opens. The other services wait for its health check (its port open), so their
secrets exist when they start.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from cryptography import x509

from services.tools.certificates import CA_KEY, HOSTS, VALID_DAYS, subject_names, write_secrets
from shared.mesh.node import ConfigError, ServiceContext, add_service_arguments
from shared.mesh.session import CA_CERTIFICATE, canonical_host, certificate_hosts


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.set_defaults(mode="router")
    parser.add_argument("--make-secrets", action="store_true",
                        help="write the secrets into the --secure DIR first when it has none (no CA key is kept)")
    parser.add_argument("--host", action="append", default=[], metavar="NAME|IP",
                        help="with --make-secrets: a name or address other hosts reach this router by, repeatable "
                             f"(always: {', '.join(HOSTS)}); secrets already there must name it")
    parser.add_argument("--run-as", metavar="UID:GID", default=None,
                        help="started as root: hand the secrets and every --hand-over DIR to this user, then run as it")
    parser.add_argument("--hand-over", action="append", default=[], type=Path, metavar="DIR",
                        help="with --run-as: a folder the services write (created)")


def run(args: argparse.Namespace) -> int:
    if args.make_secrets and args.secure is None:
        raise ConfigError("--make-secrets needs --secure DIR")
    user = _parse_user(args.run_as) if args.run_as else None
    if args.secure is not None and (Path(args.secure) / CA_KEY).exists():
        # As `secure init` leaves it: the router (under compose, its container, which mounts
        # the folder read-write) would hold what signs new identities, and never needs it.
        raise ConfigError(f"{Path(args.secure) / CA_KEY}: the CA's key is in the router's --secure folder, and the "
                          f"router never needs it: move it off this host's mesh folders (e.g. `mv "
                          f"{Path(args.secure) / CA_KEY} ~/wheelmesh-{CA_KEY}`) and start again")
    if args.host and not args.make_secrets:
        raise ConfigError("--host names the hosts of the secrets --make-secrets writes: give both")
    if args.make_secrets:
        _make_secrets(Path(args.secure), hosts=list(dict.fromkeys([*HOSTS, *args.host])))
    if user is not None:
        _drop_to(user, [Path(args.secure)] if args.secure else [], args.hand_over)
    with ServiceContext(args, "router", hub=True) as ctx:
        ctx.log.info("routing; listening on %s", args.listen or "the default endpoint")
        ctx.stop.wait()
    return 0


def _make_secrets(directory: Path, hosts: list[str]) -> None:
    """The secrets naming `hosts`, written when `directory` has none; ones already there
    must name every host, or the services of another host would be refused by TLS."""
    if (directory / CA_CERTIFICATE).exists():
        certificate = directory / "router.pem"
        try:
            named = certificate_hosts(x509.load_pem_x509_certificate(certificate.read_bytes()))
        except (OSError, ValueError) as exc:
            raise ConfigError(f"--make-secrets: {certificate} cannot be read ({exc})") from None
        missing = [host for host in map(canonical_host, hosts) if host not in named]
        if missing:
            raise ConfigError(f"--make-secrets --host {' '.join(missing)}: the secrets already in {directory} name "
                              f"{', '.join(named)}, not {', '.join(missing)}: delete {directory} to have new ones "
                              "written (every host's services then need a copy)")
        return
    directory.mkdir(parents=True, exist_ok=True)
    write_secrets(directory, subject_names(hosts), days=VALID_DAYS, keep_ca_key=False)
    print(f"wheelmesh router: wrote the secrets of a secure mesh to {directory}, for {', '.join(hosts)} "
          "(no CA key kept)", flush=True)


def _parse_user(text: str) -> tuple[int, int]:
    try:
        uid, gid = (int(part) for part in text.split(":"))
    except ValueError:
        raise ConfigError(f"--run-as {text!r}: expected UID:GID, e.g. 1000:1000") from None
    return uid, gid


def _drop_to(user: tuple[int, int], secrets: list[Path], folders: list[Path]) -> None:
    """As root: the secrets and `folders` to `user`, then become `user` (no way back)."""
    uid, gid = user
    if os.geteuid() != 0:
        if os.geteuid() != uid:
            raise ConfigError(f"--run-as {uid}:{gid} needs to start as root (or as that user)")
        return
    for folder in folders:
        folder.mkdir(parents=True, exist_ok=True)
    for top in [*secrets, *folders]:
        os.chown(top, uid, gid)
        for path in top.rglob("*") if top in secrets else ():
            os.chown(path, uid, gid)
    os.setgroups([])
    os.setgid(gid)
    os.setuid(uid)
