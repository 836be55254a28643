"""A daemon refusing plaintext says so in one line with its name once (it printed
``dvla-client: dvla-client: ...``), and exits 2."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
OFF_LOOPBACK = (
    "refusing plaintext on the non-loopback address '10.1.2.3': use --tls-dir DIR, or add "
    "--insecure-remote to force it"
)


def _site(argv: list[str], capsys: pytest.CaptureFixture[str], mp: pytest.MonkeyPatch) -> str:
    from dvla.client import main as client_main

    mp.setattr(client_main, "configure_logging", lambda *a, **k: None)  # process-wide
    assert client_main.main(argv) == 2
    return capsys.readouterr().err


def test_the_site_s_tls_errors_are_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    base = ["--site-id", "site-0", "--state-dir", str(tmp_path / "s")]
    err = _site(["--server", "10.1.2.3:50051", *base, "--insecure"], capsys, monkeypatch)
    assert err == f"dvla-client: {OFF_LOOPBACK}\n"
    err = _site(["--server", "127.0.0.1:50051", *base], capsys, monkeypatch)
    assert err == (
        "dvla-client: no --tls-dir given; pass --tls-dir DIR for mutual TLS "
        "(deploy/make-certs.sh makes the files), or --insecure for plaintext on loopback\n"
    )


def test_the_server_s_plaintext_refusal_is_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from dvla.server import main as server_main

    monkeypatch.setattr(server_main, "configure_logging", lambda *a, **k: None)
    argv = ["--config", str(ROOT / "configs" / "tests" / "numpy_2sites.yaml")]
    argv += ["--state-dir", str(tmp_path / "s"), "--listen", "10.1.2.3:0", "--insecure"]
    assert server_main.main(argv) == 2
    assert capsys.readouterr().err == f"dvla-server: {OFF_LOOPBACK}\n"
