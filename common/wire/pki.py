"""A site's certificates for Zenoh's mutual TLS: one CA, one certificate per party.

``init_ca`` makes the site's CA (ECDSA P-256, ``ca.pem`` and ``ca.key``, which stays with
whoever issues); ``issue`` makes a party's key and certificate, signed by the CA, whose
common name is ``{role}.{name}`` (``robot.r7``, ``trainer.gpu0``, ``operator.alice``,
``router.site-a``). The router's access control (``common.wire.acl``) grants by that
name, so the role is part of who a certificate is. A certificate serves both ends of a
link (server and client authentication); a router's names the hosts it listens on, which
clients verify. ``rangeteach pki init|issue|router-config`` (``common.wire.cli``) drive this.
"""

from __future__ import annotations

import datetime
import ipaddress
from collections.abc import Sequence
from pathlib import Path
from typing import Literal, get_args

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from common.atomicfile import write_new
from common.names import check_name

Role = Literal["router", "trainer", "robot", "operator"]
ROLES: tuple[str, ...] = get_args(Role)
CA_CERT = "ca.pem"
CA_KEY = "ca.key"
CA_DAYS = 3650
PARTY_DAYS = 825  # what browsers still accept; renew by issuing again
_BOTH_ENDS = (ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH)


class PkiError(ValueError):
    """A CA or certificate that cannot be made or used as asked."""


def common_name(role: Role, name: str) -> str:
    if role not in ROLES:
        raise PkiError(f"role {role!r} is not one of {', '.join(ROLES)}")
    return f"{role}.{check_name(name, role)}"


def party_files(directory: Path, role: Role, name: str) -> tuple[Path, Path]:
    """(certificate, private key) of a party, as ``issue`` writes them."""
    stem = common_name(role, name)
    return Path(directory) / f"{stem}.pem", Path(directory) / f"{stem}.key"


def init_ca(directory: Path, site: str, *, now: datetime.datetime | None = None) -> Path:
    """Write the site's CA; its certificate's path. FileExistsError if there is one."""
    directory = Path(directory)
    if (directory / CA_KEY).exists() or (directory / CA_CERT).exists():
        raise FileExistsError(f"{directory} already holds a CA: refusing to replace it")
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"rangeteach CA {site}")])
    start = now or datetime.datetime.now(datetime.UTC)
    certificate = (
        _builder(name, name, key.public_key(), start, CA_DAYS)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_usage(ca=True), critical=True)
        .sign(key, hashes.SHA256())
    )
    directory.mkdir(parents=True, exist_ok=True)
    write_new(directory / CA_KEY, _pem_key(key), 0o600)
    write_new(directory / CA_CERT, certificate.public_bytes(serialization.Encoding.PEM), 0o644)
    return directory / CA_CERT


def issue(
    directory: Path,
    role: Role,
    name: str,
    *,
    hosts: Sequence[str] = (),
    out: Path | None = None,
    now: datetime.datetime | None = None,
) -> tuple[Path, Path]:
    """A party's certificate and key (0600) in ``out`` (default: the CA's directory),
    signed by the CA in ``directory``; ``hosts``: DNS names or IP addresses it serves on."""
    ca_key, ca_certificate = _load_ca(Path(directory))
    cert_path, key_path = party_files(out or Path(directory), role, name)
    for path in (cert_path, key_path):
        if path.exists():
            raise FileExistsError(f"{path} exists: refusing to replace it")
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name(role, name))])
    start = now or datetime.datetime.now(datetime.UTC)
    builder = (
        _builder(subject, ca_certificate.subject, key.public_key(), start, PARTY_DAYS)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_usage(ca=False), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
    )
    if hosts:
        builder = builder.add_extension(
            x509.SubjectAlternativeName([_general_name(h) for h in hosts]), critical=False
        )
    certificate = builder.sign(ca_key, hashes.SHA256())
    cert_path.parent.mkdir(parents=True, exist_ok=True)
    write_new(key_path, _pem_key(key), 0o600)
    write_new(cert_path, certificate.public_bytes(serialization.Encoding.PEM), 0o644)
    return cert_path, key_path


def certificate_name(path: Path) -> str:
    """The common name of the certificate at ``path``."""
    certificate = x509.load_pem_x509_certificate(Path(path).read_bytes())
    names = certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if len(names) != 1:
        raise PkiError(f"{path}: {len(names)} common names, expected one")
    return str(names[0].value)


def _load_ca(directory: Path) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    try:
        key = serialization.load_pem_private_key((directory / CA_KEY).read_bytes(), None)
        certificate = x509.load_pem_x509_certificate((directory / CA_CERT).read_bytes())
    except (OSError, ValueError) as err:
        raise PkiError(f"no usable CA in {directory} (rangeteach pki init): {err}") from err
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise PkiError(f"{directory / CA_KEY} is not an EC key")
    return key, certificate


def _builder(
    subject: x509.Name,
    issuer: x509.Name,
    public_key: ec.EllipticCurvePublicKey,
    start: datetime.datetime,
    days: int,
) -> x509.CertificateBuilder:
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        # A little slack before now: a robot whose clock is a few minutes behind still
        # accepts a certificate issued just now.
        .not_valid_before(start - datetime.timedelta(minutes=10))
        .not_valid_after(start + datetime.timedelta(days=days))
    )


def _usage(*, ca: bool) -> x509.KeyUsage:
    return x509.KeyUsage(
        digital_signature=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=not ca,
        key_cert_sign=ca,
        crl_sign=ca,
        encipher_only=False,
        decipher_only=False,
    )


def _general_name(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
