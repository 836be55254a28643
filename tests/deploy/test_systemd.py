"""The systemd units in deploy/systemd: systemd itself accepts them, their ExecStart lines
parse with the daemons' own command lines, and their restart policy follows the exit
codes of common/exitcodes.py."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from dvla.client.main import build_parser as client_parser
from dvla.common import exitcodes
from dvla.server.main import build_parser as server_parser

UNITS = Path(__file__).resolve().parents[2] / "deploy" / "systemd"
SERVER = "dvla-server.service"
CLIENT = "dvla-client@.service"
INSTALLED_BIN = "/opt/dvla/.venv/bin/"
# Set by systemd for the service (StateDirectory=, LoadCredential=), not by the env file.
SYSTEMD_VARS = {"STATE_DIRECTORY": "/var/lib/x", "CREDENTIALS_DIRECTORY": "/run/credentials/x"}
# `systemd-analyze security` exposure, 0 (locked down) to 10, times 10: what the units
# score now (1.1 and 1.6) with some slack. Loosening the sandbox past it fails here.
MAX_EXPOSURE = 25


def _service(unit: str) -> dict[str, list[str]]:
    """The [Service] section as {key: [values]} (continuation lines joined)."""
    text = (UNITS / unit).read_text().replace("\\\n", " ")
    out: dict[str, list[str]] = {}
    section = ""
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("["):
            section = line
        elif section == "[Service]" and line and not line.startswith("#"):
            key, _, value = line.partition("=")
            out.setdefault(key, []).append(value)
    return out


def _env_example(name: str) -> dict[str, str]:
    pairs = (
        line.split("=", 1)
        for line in (UNITS / name).read_text().splitlines()
        if line and not line.startswith("#")
    )
    return {k: v for k, v in pairs}


def _argv(unit: str, env: dict[str, str], instance: str = "site-0") -> list[str]:
    """ExecStart as systemd expands it: ${X} one word, $X split at spaces, %i the instance."""
    (cmd,) = _service(unit)["ExecStart"]
    values = env | SYSTEMD_VARS
    argv: list[str] = []
    for word in shlex.split(cmd.replace("%i", instance)):
        if re.fullmatch(r"\$[A-Z_]+", word):
            argv += shlex.split(values[word[1:]])
        else:
            argv.append(re.sub(r"\$\{([A-Z_]+)\}", lambda m: values[m.group(1)], word))
    return argv


@pytest.mark.parametrize(
    ("unit", "env_file", "parser"),
    [(SERVER, "server.env.example", server_parser), (CLIENT, "client.env.example", client_parser)],
)
def test_execstart_parses_with_the_daemon_command_line(unit, env_file, parser) -> None:  # type: ignore[no-untyped-def]
    env = _env_example(env_file)
    argv = _argv(unit, env)
    assert argv[0] == INSTALLED_BIN + parser().prog
    args = parser().parse_args(argv[1:])  # exits 2 (SystemExit) on a flag the daemon lacks
    assert args.state_dir == SYSTEMD_VARS["STATE_DIRECTORY"]
    assert args.tls_dir == SYSTEMD_VARS["CREDENTIALS_DIRECTORY"]
    assert not args.insecure, "a service speaks mutual TLS"
    # The files --tls-dir needs are exactly the credentials the unit loads.
    loaded = {c.split(":")[0] for c in _service(unit)["LoadCredential"]}
    want = (
        {"ca.crt", "server.crt", "server.key"}
        if unit == SERVER
        else {"ca.crt", "site.crt", "site.key"}
    )
    assert loaded == want


def test_restart_policy_follows_the_exit_codes() -> None:
    for unit, no_restart in [
        (SERVER, {exitcodes.USAGE, exitcodes.CHECKPOINT_FAILED}),
        (CLIENT, {exitcodes.USAGE, exitcodes.REFUSED, exitcodes.CHECKPOINT_FAILED}),
    ]:
        svc = _service(unit)
        assert svc["Restart"] == ["on-failure"], unit
        assert svc["KillSignal"] == ["SIGTERM"], unit
        # A stop asked for (exit 3 after SIGTERM) is not a failure to restart or report.
        assert svc["SuccessExitStatus"] == [str(exitcodes.INTERRUPTED)], unit
        prevented = {int(c) for c in svc["RestartPreventExitStatus"][0].split()}
        assert prevented == no_restart, unit
        for restarted in (exitcodes.FAILURE, exitcodes.UNREACHABLE):
            assert restarted not in prevented, f"{unit}: exit {restarted} must be restarted"
        minutes = int(svc["TimeoutStopSec"][0].removesuffix("min"))
        assert minutes >= 10, f"{unit}: TimeoutStopSec must cover a checkpoint or a round"
    # numba's JIT needs memory that becomes executable (see the comment in the unit).
    assert "MemoryDenyWriteExecute" not in _service(SERVER)


def _analyze() -> str:
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze is not installed (apt-get install systemd)")
    return exe


def _installable(tmp_path: Path) -> tuple[Path, Path]:
    """The units copied with ExecStart pointing at this venv (verify wants the binary to
    exist), and the client template instantiated for site-0."""
    for unit in (SERVER, CLIENT):
        text = (
            (UNITS / unit)
            .read_text()
            .replace(INSTALLED_BIN, str(Path(sys.executable).parent) + "/")
        )
        (tmp_path / unit).write_text(text)
    (tmp_path / "dvla-client@site-0.service").symlink_to(CLIENT)
    return tmp_path / SERVER, tmp_path / "dvla-client@site-0.service"


def test_systemd_analyze_verify_accepts_the_units(tmp_path: Path) -> None:
    exe = _analyze()
    units = _installable(tmp_path)
    r = subprocess.run(
        [exe, "verify", "--man=no", *map(str, units)], capture_output=True, text=True, timeout=60
    )
    out = r.stdout + r.stderr
    # verify returns 0 on keys it ignores (a typo, a value it cannot parse) and prints
    # them; it may also warn about units of this machine we do not own. Ours: none.
    ours = [line for line in out.splitlines() if "dvla-" in line]
    assert r.returncode == 0 and not ours, out


def test_sandbox_exposure_stays_low(tmp_path: Path) -> None:
    exe = _analyze()
    for unit in _installable(tmp_path):
        r = subprocess.run(
            [exe, "security", "--offline=yes", f"--threshold={MAX_EXPOSURE}", str(unit)],
            capture_output=True,
            text=True,
            timeout=60,
        )
        if "Unknown option" in r.stderr or "unrecognized option" in r.stderr:
            pytest.skip(f"this systemd-analyze has no offline security review: {r.stderr[:200]}")
        assert r.returncode == 0, r.stdout[-4000:] + r.stderr
