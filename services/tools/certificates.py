"""The secrets of a secure mesh, written with `cryptography`: a certificate authority, a
certificate and key per role, the hub's and each role's Zenoh configuration. Used by
`wheelmesh secure init` and by `wheelmesh router --make-secrets` (services/tools/secure.py
says what each file is)."""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from shared.mesh.access_control import ROLES
from shared.mesh.node import ConfigError
from shared.mesh.session import CA_CERTIFICATE, secure_settings

HOSTS = ("localhost", "127.0.0.1", "::1", "sim", "router")  # compose's service names among them
VALID_DAYS = 365


CA_KEY = "ca.key"  # the CA's key: it signs new identities (keep it off the robots; a router refuses it)

def subject_names(hosts: list[str]) -> list[x509.GeneralName]:
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            if not host or any(c.isspace() for c in host):
                raise ConfigError(f"--host {host!r}: not a host name or IP address") from None
            names.append(x509.DNSName(host))
    return names


def write_secrets(directory: Path, hosts: list[x509.GeneralName], *, days: int, keep_ca_key: bool = True) -> None:
    """Every secret of a secure mesh into `directory`; without `keep_ca_key` the CA's key
    is used and forgotten (nobody can issue more certificates: new roles need new secrets)."""
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "wheelmesh certificate authority")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
          .sign(ca_key, hashes.SHA256()))
    _write_certificate(directory / CA_CERTIFICATE, ca)
    if keep_ca_key:
        _write_key(directory / CA_KEY, ca_key)
    for role in ROLES:
        key = ec.generate_private_key(ec.SECP256R1())
        certificate = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, role)]))
            .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(hosts), critical=False)
            # Each role both connects (client) and, as the hub, may listen (server).
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
        _write_certificate(directory / f"{role}.pem", certificate)
        _write_key(directory / f"{role}.key", key)
        if role != "router":  # the router's is the hub's configuration below
            _write_config(directory / f"{role}.json5", secure_settings(str(directory), role, hub=False))
    _write_config(directory / "router.json5", secure_settings(str(directory), "router", hub=True))


def _write_certificate(path: Path, certificate: x509.Certificate) -> None:
    path.write_bytes(certificate.public_bytes(serialization.Encoding.PEM))


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    path.unlink(missing_ok=True)
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(descriptor, "wb") as file:
        file.write(pem)


def _write_config(path: Path, settings: dict[str, object]) -> None:
    """Zenoh settings by config path ("transport/link/tls/...") as a nested JSON5 file."""
    nested: dict[str, object] = {}
    for key, value in settings.items():
        *parents, leaf = key.split("/")
        node = nested
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    path.write_text("// written by `wheelmesh secure init`\n" + json.dumps(nested, indent=2) + "\n")
