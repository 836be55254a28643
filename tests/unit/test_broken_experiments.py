"""A broken experiment file is exit 2 with one clear line, for every command that reads one.

Exit 1 means "restart me" to the service units (deploy/), so a daemon given a file it
can never read must not exit 1; and no command may answer with a traceback. The corpus
covers how a file goes wrong in practice: PyYAML's recursion (50,000-deep nesting), bytes
that are not UTF-8, an alias bomb, a 50 MB file, wrong types, a ``!!python`` tag, an
empty file, a directory, a missing file, binary garbage. Each command runs in-process
(its ``main``) for the corpus, and once as the real console script for the exit code.
"""

from __future__ import annotations

import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest

from tests.procs import BIN, child_env

# name -> (how to write it, a phrase its error must hold)
Writer = Callable[[Path], None]


def _bomb(p: Path) -> None:
    lines = ['a: &a ["x","x","x","x","x","x","x","x","x"]']
    for prev, cur in zip("abcdefgh", "bcdefghi", strict=True):
        lines.append(f"{cur}: &{cur} [" + ",".join([f"*{prev}"] * 9) + "]")
    p.write_text("\n".join(lines) + "\n")


CORPUS: dict[str, tuple[Writer, str]] = {
    "deep": (lambda p: p.write_text("[" * 50_000 + "]" * 50_000), "nested too deeply"),
    "latin1": (lambda p: p.write_bytes("name: café\n".encode("latin-1")), "not UTF-8"),
    "bomb": (_bomb, "invalid experiment config"),
    "huge": (
        lambda p: p.write_bytes(b"name: x\nnotes: '" + b"a" * (50 << 20) + b"'\n"),
        "bytes is not an experiment config",
    ),
    "types": (lambda p: p.write_text("name: [1, 2]\nfl: 7\n"), "invalid experiment config"),
    "pytag": (
        lambda p: p.write_text('name: !!python/object/apply:os.system ["true"]\n'),
        "!!python tags are not allowed",
    ),
    "empty": (lambda p: p.write_text(""), "empty"),
    "dir": (lambda p: p.mkdir(), "Is a directory"),
    "missing": (lambda p: None, "No such file"),
    "png": (lambda p: p.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 8), "not UTF-8"),
    "nul": (lambda p: p.write_bytes(bytes(range(128)) * 4), "not valid YAML"),
}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("corpus")
    out = {}
    for name, (write, _) in CORPUS.items():
        out[name] = root / f"{name}.yaml"
        write(out[name])
    return out


def _check(err: str, prefix: str, path: Path, phrase: str) -> None:
    assert "Traceback" not in err, err
    first, *rest = err.rstrip("\n").split("\n")
    assert first.startswith(prefix), err
    assert str(path) in first and phrase in first, err
    # A schema error lists its fields below the line that names the file; nothing else.
    assert all(line.startswith("  - ") for line in rest), err
    assert len(rest) <= 20, err


# Every decent-vla command that reads an experiment file (or a run's config.yaml).
COMMANDS: dict[str, Callable[[Path, Path], list[str]]] = {
    "run": lambda f, tmp: ["run", str(f), "--out", str(tmp / "run")],
    "run --dry-run": lambda f, tmp: ["run", "--dry-run", str(f)],
    "payload": lambda f, tmp: ["payload", str(f)],
    "pin": lambda f, tmp: ["pin", str(f)],
    "partition": lambda f, tmp: ["partition", str(f), str(tmp / "part.json")],
    "fetch": lambda f, tmp: ["fetch", str(f)],
    "fetch --dry-run": lambda f, tmp: ["fetch", "--dry-run", str(f)],
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_refuses_the_corpus_in_one_line(
    command: str,
    corpus: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from dvla.experiment import cli

    monkeypatch.setattr(cli, "configure_logging", lambda *a, **k: None)  # process-wide
    for name, path in corpus.items():
        before = path.read_bytes() if path.is_file() else None
        rc = cli.main(COMMANDS[command](path, tmp_path))
        err = capsys.readouterr().err
        assert rc == 2, (name, err)
        _check(err, f"decent-vla {command.split()[0]}: ", path, CORPUS[name][1])
        assert (path.read_bytes() if path.is_file() else None) == before  # pin rewrites
    assert not (tmp_path / "run").exists() and not (tmp_path / "part.json").exists()


def test_report_refuses_a_run_with_a_broken_config(
    corpus: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from dvla.experiment import cli

    for name in ("deep", "latin1", "pytag", "empty"):
        run = tmp_path / name
        run.mkdir()
        (run / "config.yaml").write_bytes(corpus[name].read_bytes())
        (run / "config.sha256").write_text("0" * 64)
        assert cli.main(["report", str(run)]) == 2
        _check(capsys.readouterr().err, "decent-vla report: ", run, CORPUS[name][1])


def test_server_refuses_the_corpus_in_one_line(
    corpus: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from dvla.server import main as server_main

    monkeypatch.setattr(server_main, "configure_logging", lambda *a, **k: None)
    for name, path in corpus.items():
        rc = server_main.main(["--config", str(path), "--state-dir", str(tmp_path / "state")])
        err = capsys.readouterr().err
        assert rc == 2, (name, err)
        _check(err, "dvla-server: ", path, CORPUS[name][1])
    assert not (tmp_path / "state").exists()


def test_console_scripts_exit_2(corpus: dict[str, Path], tmp_path: Path) -> None:
    """The real entry points (no in-process shortcut hides an exit 1), in parallel."""
    cases = [
        (["decent-vla", "run", str(corpus["deep"]), "--out", str(tmp_path / "r")], "deep"),
        (["decent-vla", "payload", str(corpus["latin1"])], "latin1"),
        (["dvla-server", "--config", str(corpus["deep"]), "--state-dir", str(tmp_path)], "deep"),
    ]
    started = [
        (
            subprocess.Popen(
                [str(BIN / cmd[0]), *cmd[1:]],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                env=child_env(),
                cwd=tmp_path,
            ),
            cmd,
            name,
        )
        for cmd, name in cases
    ]
    for proc, cmd, name in started:
        _out, err = proc.communicate(timeout=120)
        assert proc.returncode == 2, (cmd, err)
        prefix = "dvla-server: " if cmd[0] == "dvla-server" else f"decent-vla {cmd[1]}: "
        _check(err, prefix, corpus[name], CORPUS[name][1])
