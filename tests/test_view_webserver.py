"""The page's hardened HTTP server: hosts, origins, exposure warnings, TLS, bounded connections.

The server's behaviour behind the page's own routes (403, 413, the connection bound, the
deadline) is checked in ``tests/test_view_page.py``; here the pieces and HTTPS.
"""

from __future__ import annotations

import json
import shutil
import socket
import ssl
import subprocess
import threading
import urllib.request
from pathlib import Path

import pytest

from fleetd.errors import ConfigError
from fleetd.view.webserver import (
    BoundedServer,
    GuardedHandler,
    exposure_warnings,
    host_allowed,
    is_loopback,
    parse_origins,
    tls_context,
)


def test_only_this_servers_names_pass_the_host_check() -> None:
    """IP literals, localhost and --origin hosts pass; any other name (DNS rebinding) does not."""
    names = frozenset({"fleet.example"})
    for ok in ("127.0.0.1:8080", "localhost:8080", "LOCALHOST", "[::1]:8080", "10.1.2.3",
               "fleet.example:443", "192.168.0.5:80"):
        assert host_allowed(ok, names), ok
    for bad in (None, "", "evil.example:8080", "127.0.0.1.evil.example", "[::1",
                "fleet.example.evil", "localhost.evil:8080"):
        assert not host_allowed(bad, names), bad


def test_origins_must_be_plain_scheme_host_port() -> None:
    """--origin takes http(s)://HOST[:PORT] only; each host is accepted as a Host too."""
    origins, hosts = parse_origins(["https://Fleet.Example", "http://10.0.0.2:8080/"])
    assert origins == {"https://fleet.example", "http://10.0.0.2:8080"}
    assert hosts == {"fleet.example", "10.0.0.2"}
    for bad in ("fleet.example", "ftp://x", "https://x/path", "https://u@x", "https://x?q=1"):
        with pytest.raises(ConfigError, match="--origin"):
            parse_origins([bad])


def test_listening_beyond_loopback_warns_who_can_act_and_about_clear_tokens() -> None:
    """Loopback: no warning; any other address: anyone can e-stop; without TLS: tokens in clear."""
    for host in ("127.0.0.1", "127.0.0.2", "localhost", "::1", "[::1]"):
        assert is_loopback(host) and exposure_warnings("x", host, 1, False) == [], host
    for host in ("0.0.0.0", "::", "", "192.168.1.5", "10.0.0.2"):
        assert not is_loopback(host), host
    warn = exposure_warnings("fleetd view", "0.0.0.0", 8080, False)
    assert len(warn) == 2
    assert "anyone who reaches that address can e-stop the fleet and read its state" in warn[0]
    assert "tokens and session cookies cross the network in clear" in warn[1]
    assert len(exposure_warnings("fleetd view", "0.0.0.0", 8080, True)) == 1  # TLS
    assert len(exposure_warnings("the Foxglove server", "0.0.0.0", 8765, None)) == 1


def self_signed(folder: Path) -> tuple[Path, Path]:
    """A self-signed certificate for 127.0.0.1 and its key (openssl)."""
    cert, key = folder / "cert.pem", folder / "key.pem"
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
         "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1",
         "-keyout", str(key), "-out", str(cert)],
        check=True, capture_output=True, timeout=60,
    )
    return cert, key


def test_tls_options_go_together_and_bad_files_are_config_errors(tmp_path: Path) -> None:
    """--tls-cert without --tls-key (or the reverse) or unreadable PEM: ConfigError."""
    assert tls_context(None, None) is None
    with pytest.raises(ConfigError, match="go together"):
        tls_context(tmp_path / "c.pem", None)
    with pytest.raises(ConfigError, match="go together"):
        tls_context(None, tmp_path / "k.pem")
    (tmp_path / "c.pem").write_text("not a certificate")
    with pytest.raises(ConfigError, match="cannot load"):
        tls_context(tmp_path / "c.pem", tmp_path / "c.pem")


class Hello(GuardedHandler):
    def do_GET(self) -> None:
        self.send_json(200, {"hello": self.server.scheme})


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")
def test_https_serves_tls_only_and_a_slow_handshake_blocks_no_one(tmp_path: Path) -> None:
    """With TLS: HTTPS works, plain HTTP gets nothing; a silent client does not stop others."""
    cert, key = self_signed(tmp_path)
    server = BoundedServer(("127.0.0.1", 0), Hello, tls=tls_context(cert, key), io_timeout_s=2.0)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    port = server.server_address[1]
    try:
        silent = socket.create_connection(("127.0.0.1", port))  # never sends a ClientHello
        ctx = ssl.create_default_context(cafile=str(cert))
        with urllib.request.urlopen(f"https://127.0.0.1:{port}/", context=ctx, timeout=10) as r:
            assert json.loads(r.read()) == {"hello": "https"}
        with pytest.raises(OSError):
            urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10).read()
        silent.close()
    finally:
        server.shutdown()
        server.server_close()
