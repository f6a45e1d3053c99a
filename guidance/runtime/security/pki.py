"""A certificate authority and one certificate per part, with ``cryptography`` (X.509, ECDSA P-256).

Files written into a directory (PEM): ``ca.pem`` and ``ca-key.pem`` (the authority; keep its
key off the flying hosts), ``router.pem``/``router-key.pem`` (the router's: its SAN names every
host it is dialled as), and ``{part}.pem``/``{part}-key.pem`` per part, whose common name is the
part's name (the identity the router's access control matches, docs/security.md).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import os
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from guidance.runtime.security.files import write_file

__all__ = ["CA_CERT", "CA_KEY", "DEFAULT_HOSTS", "cert_path", "key_path", "issue_ca", "issue_leaf"]

CA_CERT, CA_KEY = "ca.pem", "ca-key.pem"
DEFAULT_HOSTS = ("127.0.0.1", "localhost")
VALID_DAYS = 825  # the longest leaf lifetime Apple and browsers accept; regenerate with `certs` when it ends


def cert_path(directory: Path, name: str) -> Path:
    return directory / f"{name}.pem"


def key_path(directory: Path, name: str) -> Path:
    return directory / f"{name}-key.pem"


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "swarm-guidance"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    write_file(path, pem, secret=True)  # a private key: owner only


def _load(directory: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey]:
    cert = x509.load_pem_x509_certificate(cert_path(directory, "ca").read_bytes())
    key = serialization.load_pem_private_key(key_path(directory, "ca").read_bytes(), password=None)
    return cert, key  # type: ignore[return-value]


def issue_ca(directory: Path, common_name: str | None = None) -> None:
    """A self-signed CA in ``directory`` (``ca.pem``, ``ca-key.pem``).

    Its name is unique (a random suffix): two authorities of one name make a peer report a
    signature error instead of an unknown CA.
    """
    common_name = common_name or f"swarm-guidance CA {os.urandom(4).hex()}"
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(_name(common_name)).issuer_name(_name(common_name))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=VALID_DAYS + 1))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    directory.mkdir(parents=True, exist_ok=True)
    write_file(cert_path(directory, "ca"), cert.public_bytes(serialization.Encoding.PEM), secret=False)
    _write_key(key_path(directory, "ca"), key)


def _san(hosts: list[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def issue_leaf(directory: Path, name: str, hosts: list[str] | None = None) -> None:
    """``{name}.pem`` and ``{name}-key.pem`` signed by the CA in ``directory``; CN ``name``.

    Every leaf may serve and connect (a router also dials other routers); ``hosts`` (IPs or
    DNS names) go into the SAN, which the other end checks against the host it dialled.
    """
    ca_cert, ca_key = _load(directory)
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(_name(name)).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=VALID_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(_san(list(hosts or [name]))), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    write_file(cert_path(directory, name), cert.public_bytes(serialization.Encoding.PEM), secret=False)
    _write_key(key_path(directory, name), key)
