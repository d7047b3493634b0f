"""The TLS files of `disco serve --tls self-signed` (app/tls.py): the CA and the server
certificate it signs, their names, no silent overwrite, the coverage check; a real TLS handshake
(Python's ssl, in memory) trusting the CA; the CLI's errors for options that exclude each other."""

from __future__ import annotations

import ipaddress
import socket
import ssl
import stat
from collections.abc import Callable
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID

from app.server import ServeError, ServerSettings, resolve_tls
from app.tls import HostNames, TlsError, cert_names, ensure_self_signed, local_names

NAMES = HostNames(
    dns=frozenset({"localhost", "lab-pc.example"}),
    ips=frozenset(ipaddress.ip_address(a) for a in ("127.0.0.1", "::1", "10.1.2.3")),
)


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _handshake(ca: Path, cert: Path, key: Path, server_name: str) -> None:
    """A TLS handshake between a server presenting ``cert`` and a client trusting only
    ``ca`` that expects ``server_name`` (raises ``ssl.SSLCertVerificationError`` if refused)."""
    server_ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    server_ctx.load_cert_chain(cert, key)
    client_ctx = ssl.create_default_context(cafile=str(ca))
    c_in, c_out, s_in, s_out = (ssl.MemoryBIO() for _ in range(4))
    client = client_ctx.wrap_bio(c_in, c_out, server_hostname=server_name)
    server = server_ctx.wrap_bio(s_in, s_out, server_side=True)
    done = {"client": False, "server": False}
    ends = (("client", client, c_out, s_in), ("server", server, s_out, c_in))
    for _ in range(20):
        for name, end, out, peer_in in ends:
            if not done[name]:
                try:
                    end.do_handshake()
                    done[name] = True
                except ssl.SSLWantReadError:
                    pass
            peer_in.write(out.read())
        if all(done.values()):
            return
    raise AssertionError("the handshake did not finish")


def test_the_ca_signs_a_server_certificate_for_the_names(tmp_path: Path) -> None:
    files = ensure_self_signed(tmp_path / "tls", NAMES)
    assert files.made and files.ca is not None
    ca, server = _cert(files.ca), _cert(files.cert)
    server.verify_directly_issued_by(ca)  # raises if the signature does not verify
    basic = ca.extensions.get_extension_for_class(x509.BasicConstraints).value
    assert basic.ca and basic.path_length == 0
    assert not server.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    eku = server.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert ExtendedKeyUsageOID.SERVER_AUTH in eku
    dns, ips = cert_names(server)
    assert dns == set(NAMES.dns) and ips == set(NAMES.ips)
    for key in (files.key, files.ca.with_name("ca-key.pem")):
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, key
    _handshake(files.ca, files.cert, files.key, "lab-pc.example")
    _handshake(files.ca, files.cert, files.key, "10.1.2.3")
    with pytest.raises(ssl.SSLCertVerificationError):
        _handshake(files.ca, files.cert, files.key, "elsewhere.example")


def test_existing_files_are_reused_never_overwritten(tmp_path: Path) -> None:
    first = ensure_self_signed(tmp_path, NAMES)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    again = ensure_self_signed(tmp_path, NAMES)
    assert not again.made
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    assert again.cert == first.cert and again.ca == first.ca


def test_a_certificate_that_no_longer_covers_the_names_is_refused(tmp_path: Path) -> None:
    files = ensure_self_signed(tmp_path, NAMES)
    assert files.ca is not None
    ca_before, cert_before = files.ca.read_bytes(), files.cert.read_bytes()
    moved = HostNames(NAMES.dns | {"new-name"}, NAMES.ips | {ipaddress.ip_address("10.9.9.9")})
    with pytest.raises(TlsError, match="does not cover new-name, 10.9.9.9.*--tls-regenerate"):
        ensure_self_signed(tmp_path, moved)
    assert files.cert.read_bytes() == cert_before  # refused: nothing changed
    renewed = ensure_self_signed(tmp_path, moved, regenerate=True)
    assert renewed.made and files.cert.read_bytes() != cert_before
    assert files.ca.read_bytes() == ca_before  # the same CA: trusted PCs need nothing new
    _cert(renewed.cert).verify_directly_issued_by(_cert(files.ca))
    assert "new-name" in cert_names(_cert(renewed.cert))[0]


def test_a_half_missing_ca_is_refused(tmp_path: Path) -> None:
    files = ensure_self_signed(tmp_path, NAMES)
    assert files.ca is not None
    files.ca.unlink()
    with pytest.raises(TlsError, match="ca-key.pem exists but .*ca.pem does not"):
        ensure_self_signed(tmp_path, NAMES, regenerate=True)


def test_a_server_certificate_of_another_ca_is_refused(tmp_path: Path) -> None:
    ensure_self_signed(tmp_path / "a", NAMES)
    ensure_self_signed(tmp_path / "b", NAMES)
    (tmp_path / "a" / "server.pem").write_bytes((tmp_path / "b" / "server.pem").read_bytes())
    with pytest.raises(TlsError, match="not issued by this CA"):
        ensure_self_signed(tmp_path / "a", NAMES)


def test_local_names_hold_this_machine_and_the_host_option() -> None:
    names = local_names(["study-host.example", "0.0.0.0", "[fd00::7]"])
    assert {"localhost", socket.gethostname().lower(), "study-host.example"} <= names.dns
    want = {ipaddress.ip_address(a) for a in ("127.0.0.1", "::1", "fd00::7")}
    assert want <= names.ips
    assert ipaddress.ip_address("0.0.0.0") not in names.ips
    assert not any(ip.is_link_local for ip in names.ips)


def test_resolve_tls_makes_the_files_beside_the_sqlite_database(tmp_path: Path) -> None:
    settings = ServerSettings(database_url=f"sqlite:///{tmp_path}/s.db", tls_self_signed=True)
    files = resolve_tls(settings)
    assert files is not None and files.ca == tmp_path / "disco-tls" / "ca.pem"
    assert settings.scheme == "https" and ServerSettings().scheme == "http"
    again = ServerSettings(database_url=f"sqlite:///{tmp_path}/s.db", tls_cert=files.cert)
    with pytest.raises(ServeError, match="--tls-cert and --tls-key go together"):
        resolve_tls(again)
    mismatched = ServerSettings(tls_cert=files.cert, tls_key=files.ca.with_name("ca-key.pem"))
    with pytest.raises(ServeError, match="cannot be used"):
        resolve_tls(mismatched)
    assert resolve_tls(ServerSettings(tls_cert=files.cert, tls_key=files.key)) is not None


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--tls", "self-signed", "--tls-cert", "c.pem", "--tls-key", "k.pem"], "exclude each"),
        (["--tls", "bogus"], "--tls takes self-signed"),
        (["--tls-key", "k.pem"], "go together"),
        (["--tls-regenerate"], "applies to --tls self-signed only"),
        (["--tls-cert", "nofile.pem", "--tls-key", "nofile.pem"], "no such file"),
    ],
)
def test_tls_option_errors_are_one_line(
    run_cli: Callable[..., tuple[int, str, str]],
    tmp_path: Path,
    args: list[str],
    message: str,
) -> None:
    code, _, err = run_cli("serve", "--db", f"sqlite:///{tmp_path}/x.db", "--port", "0", *args)
    assert code == 2 and message in err and "Traceback" not in err, err
    assert not (tmp_path / "x.db").exists()  # refused before anything started


def test_behind_a_proxy_on_other_ports_the_view_origin_is_the_proxys(tmp_path: Path) -> None:
    """`--public-view-port`: the page embeds the view from the proxy's port, in the request's
    scheme; the page's CSP allows that frame, and the view may be framed by its own host."""
    from fastapi.testclient import TestClient
    from starlette.requests import Request

    from app.server import build_server, create_app

    settings = ServerSettings(
        database_url=f"sqlite:///{tmp_path}/p.db",
        admin_password="proxy-test-password",
        admin_file=tmp_path / "admin.json",
        demo_studies=False,
        loop_process=False,
        training_jobs=False,
        port=8000,
        view_port=8001,
        public_view_port=8443,
    )
    server = build_server(settings)
    scope = {
        "type": "http",
        "scheme": "https",
        "server": ("study.example.org", 443),
        "path": "/p/tok",
        "query_string": b"",
        "headers": [(b"host", b"study.example.org")],
    }
    assert server.view_url(Request(scope), "tok") == "https://study.example.org:8443/view/tok/"
    with TestClient(create_app(server), base_url="https://study.example.org") as c:
        page_csp = c.get("/").headers["content-security-policy"]
        assert "frame-src 'self' https://study.example.org:8443;" in page_csp
        view = c.get("/view/nope/")
        assert view.status_code == 403
        csp = view.headers["content-security-policy"]
        assert csp == "frame-ancestors 'self' https://study.example.org:*"
