"""Development keys for the rig's zenoh sessions: one CA, one certificate per role.

:func:`init_keys` writes, into one folder (created with mode 0700):

- ``ca.pem`` (the CA certificate every session trusts) and ``ca.key`` (its private
  key, needed only to issue further certificates; keep it off the rig in production),
- ``<role>.pem`` and ``<role>.key`` for every role of
  :data:`roller_rig.drivers.zenoh_session.ROLES`: the certificate's subject common name
  is the role name, which is what the sessions' access-control rules match
  (docs/security.md).

Private keys are written with mode 0600. Keys are ECDSA P-256, certificates SHA-256
signed; every leaf carries the subject alternative names ``localhost``, ``127.0.0.1``
and ``::1`` (zenoh's TLS client checks the listener's name) and the TLS server and
client extended key usages (every session may listen and connect).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from roller_rig.drivers.zenoh_session import (
    CA_FILE,
    KEYS_ENV,
    ROLES,
    key_files,
    resolve_keys_dir,
)
from roller_rig.rig.errors import ConfigError

CA_KEY_FILE = "ca.key"
"""The CA's private key in the keys folder."""


@dataclass(frozen=True, slots=True)
class KeysReport:
    """What :func:`init_keys` did: the folder, and the files it wrote."""

    folder: Path
    written: tuple[Path, ...]


def _write(path: Path, data: bytes, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)
    os.chmod(path, mode)


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def _name(cn: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "roller-rig development"),
            x509.NameAttribute(NameOID.COMMON_NAME, cn),
        ]
    )


def _issue(
    subject: str,
    key: ec.EllipticCurvePrivateKey,
    issuer: x509.Name,
    issuer_key: ec.EllipticCurvePrivateKey,
    days: int,
    ca: bool,
) -> x509.Certificate:
    now = datetime.datetime.now(datetime.UTC)
    b = (
        x509.CertificateBuilder()
        .subject_name(_name(subject))
        .issuer_name(issuer)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
    )
    if ca:
        b = b.add_extension(
            x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=True,
                crl_sign=True, encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
    else:
        b = (
            b.add_extension(
                x509.SubjectAlternativeName(
                    [
                        x509.DNSName("localhost"),
                        x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
                        x509.IPAddress(ipaddress.ip_address("::1")),
                    ]
                ),
                critical=False,
            )
            .add_extension(
                x509.ExtendedKeyUsage(
                    [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                ),
                critical=False,
            )
            .add_extension(
                x509.KeyUsage(
                    digital_signature=True, content_commitment=False, key_encipherment=False,
                    data_encipherment=False, key_agreement=False, key_cert_sign=False,
                    crl_sign=False, encipher_only=False, decipher_only=False,
                ),
                critical=True,
            )
        )
    return b.sign(issuer_key, hashes.SHA256())


def init_keys(
    folder: str | Path,
    roles: Sequence[str] = ROLES,
    days: int = 365,
    force: bool = False,
) -> KeysReport:
    """Create a development CA and one certificate and key per role in ``folder``.

    folder: created (mode 0700) if missing; an existing folder is tightened to 0700.
    roles: the roles to issue (default all of ROLES); days: validity [days], 1..3650.
    force: overwrite existing files; without it, a folder that already holds a ca.pem
    is a ConfigError (new role certificates would not match the old CA's peers).
    """
    if not 1 <= days <= 3650:
        raise ConfigError(f"certificate validity {days} days is outside 1..3650")
    unknown = [r for r in roles if r not in ROLES]
    if unknown:
        raise ConfigError(f"unknown role(s) {', '.join(unknown)}; known: {', '.join(ROLES)}")
    d = Path(folder).expanduser()
    if (d / CA_FILE).exists() and not force:
        raise ConfigError(
            f"{d / CA_FILE} exists: keys are already initialised there "
            "(use --force to replace all of them)"
        )
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    ca_key = _key()
    ca_name = _name("roller-rig development CA")
    ca_cert = _issue("roller-rig development CA", ca_key, ca_name, ca_key, days, ca=True)
    written = [d / CA_FILE, d / CA_KEY_FILE]
    _write(d / CA_KEY_FILE, _pem_key(ca_key), 0o600)
    _write(d / CA_FILE, ca_cert.public_bytes(serialization.Encoding.PEM), 0o644)
    for role in roles:
        cert_path, key_path = key_files(d, role)
        k = _key()
        cert = _issue(role, k, ca_name, ca_key, days, ca=False)
        _write(key_path, _pem_key(k), 0o600)
        _write(cert_path, cert.public_bytes(serialization.Encoding.PEM), 0o644)
        written += [cert_path, key_path]
    return KeysReport(d, tuple(written))


def ensure_keys(folder: str | Path) -> bool:
    """Create the keys in ``folder`` unless it already holds a CA; True if created."""
    d = Path(folder).expanduser()
    if (d / CA_FILE).exists():
        return False
    init_keys(d)
    return True


def keys_for_run(out_dir: str | Path) -> Path:
    """The keys folder for a self-contained run (``rig demo``): the configured default
    (:func:`resolve_keys_dir` of ""), if it holds a CA; otherwise development keys
    created in ``<out_dir>/keys`` (kept for the next run), named by $ROLLER_RIG_KEYS for
    this process and its children."""
    default = resolve_keys_dir("")
    if (default / CA_FILE).exists():
        return default
    folder = Path(out_dir) / "keys"
    ensure_keys(folder)
    os.environ[KEYS_ENV] = str(folder)
    return folder


def check_permissions(folder: str | Path) -> list[str]:
    """Problems with the keys folder's permissions (empty: none): the folder must not
    be accessible to group or others, nor any ``*.key`` file readable by them."""
    d = Path(folder).expanduser()
    out: list[str] = []
    if stat.S_IMODE(d.stat().st_mode) & 0o077:
        out.append(f"{d} is accessible to group or others (chmod 700 {d})")
    for k in sorted(d.glob("*.key")):
        if stat.S_IMODE(k.stat().st_mode) & 0o077:
            out.append(f"{k} is readable by group or others (chmod 600 {k})")
    return out
