"""TLS for ``disco serve``: a certificate and key given by the experimenter
(``--tls-cert/--tls-key``), or a local CA and a server certificate it signs
(``--tls self-signed``), made on first start for this machine's names and addresses.

The self-signed files live in one folder (:func:`core.settings.tls_dir_for`: beside a SQLite
database, or ``$DISCO_TLS_DIR``): ``ca.pem`` (the CA certificate, the one file participant PCs
trust), ``ca-key.pem``, ``server.pem`` and ``server-key.pem`` (keys mode 0600). Nothing is ever
overwritten silently: existing files are reused; a server certificate that no longer covers the
machine's names (a new address, another ``--host``) or has expired is refused with a message, and
``--tls-regenerate`` issues a new one from the *same* CA, so PCs that trust it need nothing new.
A CA that is missing while its certificate is not (or the reverse) is refused too: a new CA
would have to be trusted again on every participant PC.

Keys are ECDSA P-256. The CA may sign server certificates only (path length 0). A server
certificate is valid for :data:`SERVER_DAYS` days, the longest macOS accepts from any CA.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import ipaddress
import os
import socket
import ssl
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

CA_DAYS = 3650
SERVER_DAYS = 825
CA_NAME = "disco-study local CA"
REGENERATE_FLAG = "--tls-regenerate"
WILDCARD_HOSTS = ("", "0.0.0.0", "::")
IPAddress = ipaddress.IPv4Address | ipaddress.IPv6Address


class TlsError(ValueError):
    """TLS files that cannot be used or made: one line for the CLI, saying what to do."""


@dataclass(frozen=True)
class TlsFiles:
    """The certificate chain and key a server presents, and (self-signed) the CA to trust."""

    cert: Path
    key: Path
    ca: Path | None = None
    made: bool = False  # the server certificate was issued on this start


@dataclass(frozen=True)
class HostNames:
    """The DNS names and IP addresses a server certificate must hold."""

    dns: frozenset[str]
    ips: frozenset[IPAddress]

    def missing_from(self, cert: x509.Certificate) -> list[str]:
        """The names and addresses of ``self`` that ``cert``'s subjectAltName lacks."""
        dns, ips = cert_names(cert)
        return sorted(self.dns - dns) + sorted(str(ip) for ip in self.ips - ips)


# ----------------------------------------------------------------------------- names
def local_names(hosts: Iterable[str] = ()) -> HostNames:
    """This machine's names and addresses: ``localhost``, its host name and fully qualified
    name, 127.0.0.1 and ::1, every non-loopback address of its interfaces (IPv6 link-local
    ones excepted: a URL cannot use them without a zone), and each of ``hosts`` (``--host``;
    a wildcard address adds nothing)."""
    dns = {"localhost"}
    ips: set[IPAddress] = {ipaddress.ip_address("127.0.0.1"), ipaddress.ip_address("::1")}
    for name in (socket.gethostname(), socket.getfqdn()):
        if name:
            dns.add(name.lower())
    ips.update(interface_addresses())
    for host in hosts:
        host = host.strip().strip("[]")
        if host in WILDCARD_HOSTS:
            continue
        try:
            ips.add(ipaddress.ip_address(host))
        except ValueError:
            dns.add(host.lower())
    return HostNames(frozenset(dns), frozenset(ips))


def interface_addresses() -> set[IPAddress]:
    """The non-loopback IPv4 and global IPv6 addresses of this machine's interfaces (Linux:
    ``SIOCGIFADDR`` per interface and ``/proc/net/if_inet6``; elsewhere what the host name
    resolves to)."""
    found: set[IPAddress] = set()
    siocgifaddr = 0x8915
    with contextlib.suppress(OSError), socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _, name in socket.if_nameindex():
            with contextlib.suppress(OSError):
                req = struct.pack("256s", name.encode()[:15])
                found.add(ipaddress.ip_address(fcntl.ioctl(s.fileno(), siocgifaddr, req)[20:24]))
    with contextlib.suppress(OSError):
        for line in Path("/proc/net/if_inet6").read_text().splitlines():
            found.add(ipaddress.ip_address(bytes.fromhex(line.split()[0])))
    if not found:
        with contextlib.suppress(OSError):
            for info in socket.getaddrinfo(socket.gethostname(), None):
                found.add(ipaddress.ip_address(str(info[4][0]).split("%", 1)[0]))
    return {ip for ip in found if not ip.is_loopback and not ip.is_link_local}


def cert_names(cert: x509.Certificate) -> tuple[set[str], set[IPAddress]]:
    """The DNS names (lower case) and IP addresses of ``cert``'s subjectAltName."""
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return set(), set()
    dns = {n.lower() for n in san.get_values_for_type(x509.DNSName)}
    return dns, set(san.get_values_for_type(x509.IPAddress))


# ----------------------------------------------------------------------------- files
def self_signed_files(folder: Path) -> TlsFiles:
    """Where the self-signed files of ``folder`` are (made or not)."""
    return TlsFiles(cert=folder / "server.pem", key=folder / "server-key.pem", ca=folder / "ca.pem")


def _ca_key_path(files: TlsFiles) -> Path:
    assert files.ca is not None
    return files.ca.with_name("ca-key.pem")


def ensure_self_signed(folder: Path, names: HostNames, regenerate: bool = False) -> TlsFiles:
    """The self-signed files in ``folder``, made where missing: a CA on first start, and a
    server certificate for ``names`` signed by it. An existing server certificate is reused if
    it covers ``names``, is in date and was signed by this CA; otherwise :class:`TlsError`
    says why, unless ``regenerate``, which issues a new one from the same CA."""
    files = self_signed_files(folder)
    assert files.ca is not None
    ca_key_path = _ca_key_path(files)
    if files.ca.exists() != ca_key_path.exists():
        have, lack = (files.ca, ca_key_path) if files.ca.exists() else (ca_key_path, files.ca)
        raise TlsError(
            f"{have} exists but {lack} does not: restore it, or move the folder {folder} away "
            "to make a new CA (which every participant PC must then trust again)"
        )
    folder.mkdir(parents=True, exist_ok=True)
    if not files.ca.exists():
        ca_key, ca_cert = make_ca()
        _write_key(ca_key_path, ca_key)
        _write(files.ca, ca_cert.public_bytes(serialization.Encoding.PEM))
    ca_cert = _load_cert(files.ca)
    ca_key = _load_key(ca_key_path)
    if files.cert.exists() != files.key.exists():
        if not regenerate:
            raise TlsError(
                f"only one of {files.cert} and {files.key} exists: "
                f"start once with {REGENERATE_FLAG} to issue a new server certificate"
            )
    elif files.cert.exists():
        problem = server_cert_problem(_load_cert(files.cert), ca_cert, names)
        if problem is None:
            return files
        if not regenerate:
            raise TlsError(
                f"the server certificate {files.cert} {problem}: start once with "
                f"{REGENERATE_FLAG} to issue a new one from the same CA ({files.ca}; PCs that "
                "trust it need nothing new)"
            )
    key, cert = make_server_cert(ca_key, ca_cert, names)
    for path in (files.cert, files.key):
        path.unlink(missing_ok=True)
    _write_key(files.key, key)
    _write(files.cert, cert.public_bytes(serialization.Encoding.PEM))
    return TlsFiles(cert=files.cert, key=files.key, ca=files.ca, made=True)


def server_cert_problem(
    cert: x509.Certificate, ca: x509.Certificate, names: HostNames, now: dt.datetime | None = None
) -> str | None:
    """Why ``cert`` cannot serve ``names`` under ``ca`` (``None``: it can)."""
    now = now or dt.datetime.now(dt.UTC)
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        return "was not issued by this CA"
    if now >= cert.not_valid_after_utc:
        return f"expired on {cert.not_valid_after_utc:%Y-%m-%d}"
    missing = names.missing_from(cert)
    if missing:
        return f"does not cover {', '.join(missing)}"
    return None


def make_ca(now: dt.datetime | None = None) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A new CA key and its self-signed certificate (may sign server certificates only)."""
    now = now or dt.datetime.now(dt.UTC)
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name(
        [
            x509.NameAttribute(NameOID.COMMON_NAME, f"{CA_NAME} ({socket.gethostname()})"),
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "disco-study"),
        ]
    )
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=CA_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(ski, critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def make_server_cert(
    ca_key: ec.EllipticCurvePrivateKey,
    ca_cert: x509.Certificate,
    names: HostNames,
    now: dt.datetime | None = None,
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A new server key and a certificate for ``names`` signed by the CA."""
    now = now or dt.datetime.now(dt.UTC)
    key = ec.generate_private_key(ec.SECP256R1())
    alt: list[x509.GeneralName] = [x509.DNSName(n) for n in sorted(names.dns)]
    alt += [x509.IPAddress(ip) for ip in sorted(names.ips, key=lambda ip: (ip.version, ip))]
    ca_ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, socket.gethostname())]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=SERVER_DAYS))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=False,
                crl_sign=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(x509.SubjectAlternativeName(alt), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def check_pair(cert: Path, key: Path) -> TlsFiles:
    """``--tls-cert`` / ``--tls-key`` checked before the server starts: both readable PEM files
    that belong together (an encrypted key is refused: the server starts unattended)."""
    for what, path in (("--tls-cert", cert), ("--tls-key", key)):
        if not path.is_file():
            raise TlsError(f"{what} {path}: no such file")
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    try:
        context.load_cert_chain(str(cert), str(key), password=lambda: b"")
    except ssl.SSLError as exc:
        raise TlsError(
            f"--tls-cert {cert} / --tls-key {key} cannot be used ({exc.reason or exc}): "
            "expected PEM files, the key unencrypted and matching the certificate"
        ) from None
    except OSError as exc:
        raise TlsError(f"cannot read the TLS files: {exc}") from None
    return TlsFiles(cert=cert, key=key)


def trust_hint(ca: Path) -> str:
    """One line saying how a participant PC (Debian/Ubuntu; Chrome on Linux) trusts ``ca``."""
    return (
        f"trust it on each participant PC (copy {ca.name} there): Debian/Ubuntu "
        "`sudo cp ca.pem /usr/local/share/ca-certificates/disco.crt && sudo update-ca-certificates`"
        "; Chrome/Chromium on Linux `certutil -d sql:$HOME/.pki/nssdb -A -t C,, -n disco-study "
        "-i ca.pem`; Windows and macOS: docs/deployment.md"
    )


def _load_cert(path: Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except ValueError:
        raise TlsError(f"{path} is not a PEM certificate") from None


def _load_key(path: Path) -> ec.EllipticCurvePrivateKey:
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (ValueError, TypeError):
        raise TlsError(f"{path} is not an unencrypted PEM key") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise TlsError(f"{path} is not an EC key")
    return key


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    _write(path, pem, mode=0o600)


def _write(path: Path, data: bytes, mode: int = 0o644) -> None:
    """Create ``path`` (never replacing a file: ``O_EXCL``) with ``mode``."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)  # whatever the umask
