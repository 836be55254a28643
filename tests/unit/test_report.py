"""Run reports: the per-round table, the curves PNG, the multi-run summary and the errors
that name the file at fault."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dvla.experiment.report import (
    LOSS_BYTES_PNG,
    PNG_MAGIC,
    ReportError,
    build_report,
    human_bytes,
    report_command,
)

NUMPY_CONFIG = """\
name: {name}
backend: {{name: numpy}}
data: {{partitioning: {{num_clients: 2}}}}
fl: {{rounds: 4, local_steps: 2, strategy: {strategy}}}
"""
# The same experiment with an int8 delta and an NF4 broadcast.
NUMPY_INT8_CONFIG = NUMPY_CONFIG + "transfer: {{delta_codec: int8, broadcast_codec: nf4}}\n"

LEROBOT_CONFIG = """\
name: {name}
backend: {{name: lerobot, policy: smolvla, pretrained: lerobot/smolvla_base, scope: lora,
          lora: {{r: 64, alpha: 128}}}}
data: {{repo_id: HuggingFaceVLA/libero, partitioning: {{num_clients: 8}}}}
fl: {{rounds: 4, local_steps: 250, strategy: {strategy}}}
"""


def round_line(r: int, loss: float | None, **extra: object) -> str:
    obj = {
        "round": r,
        "num_sites": 2,
        "train_loss": loss,
        "bytes_up_wire": 1_500_000 * r,
        "bytes_down_wire": 2_000,
        "bytes_up_raw": 3_000_000,
        "bytes_down_raw": 4_000,
        "duration_s": 12.25,
        "aggregation_s": 0.5,
        "sites": {
            "site-0": {"num_samples": 10, "train_loss": loss},
            "site-1": {"num_samples": 12, "train_loss": loss},
        },
    }
    return json.dumps({**obj, **extra})


def make_run(
    root: Path,
    name: str,
    lines: list[str],
    *,
    config: str = NUMPY_CONFIG,
    strategy: str = "{name: fedavg}",
) -> Path:
    run = root / name
    (run / "server").mkdir(parents=True)
    (run / "config.yaml").write_text(config.format(name=name, strategy=strategy))
    (run / "server" / "rounds.jsonl").write_text("\n".join(lines) + "\n")
    return run


@pytest.fixture
def run_a(tmp_path: Path) -> Path:
    return make_run(
        tmp_path,
        "run_a",
        [
            round_line(1, 0.9),
            round_line(2, 0.5, val_loss=0.6, success_rate=0.25),
            round_line(3, 0.4, val_loss=0.55, success_rate=0.5),
            round_line(4, 0.3, val_loss=0.58, success_rate=0.5),
        ],
    )


def test_human_bytes() -> None:
    assert [
        human_bytes(n) for n in (0, 999, 1_000, 1_500_000, 7_240_000_000, 3_000_000_000_000)
    ] == ["0 B", "999 B", "1.00 kB", "1.50 MB", "7.24 GB", "3.00 TB"]


def test_single_run_table_png_and_markdown(run_a: Path) -> None:
    report = build_report([run_a])
    lines = report.text.splitlines()
    assert lines[0] == "# run_a (run_a): 4/4 rounds"
    header = [c.strip() for c in lines[2].strip("|").split("|")]
    assert header == [
        "round",
        "train_loss",
        "val_loss",
        "success",
        "sites",
        "up",
        "down",
        "duration_s",
    ]
    row1 = [c.strip() for c in lines[4].strip("|").split("|")]
    assert row1 == ["1", "0.9000", "-", "-", "2", "1.50 MB", "2.00 kB", "12.2"]
    row3 = [c.strip() for c in lines[6].strip("|").split("|")]
    assert row3 == ["3", "0.4000", "0.5500", "50.00%", "2", "4.50 MB", "2.00 kB", "12.2"]
    assert lines[-2] == "total: up 15.00 MB, down 8.00 kB (wire), 49.0 s"
    assert lines[-1] == "codecs: bf16"
    png = run_a / "report" / "curves.png"
    md = run_a / "report" / "rounds.md"
    by_bytes = run_a / "report" / LOSS_BYTES_PNG
    assert set(report.files) == {png, md, by_bytes}
    assert by_bytes.read_bytes()[:8] == PNG_MAGIC and by_bytes.stat().st_size > 1000
    assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 1000
    assert md.read_text() == report.text + "\n"
    run = report.runs[0]
    assert (run.final_train_loss, run.best_val_loss, run.best_success) == (0.3, 0.55, (0.5, 3))


def test_loss_only_run_has_no_eval_columns_and_out_dir(tmp_path: Path) -> None:
    run = make_run(tmp_path, "plain", [round_line(1, 1.0), round_line(2, None)])
    out = tmp_path / "elsewhere"
    report = build_report([run], out)
    header = [c.strip() for c in report.text.splitlines()[2].strip("|").split("|")]
    assert "val_loss" not in header and "success" not in header
    assert (out / "curves.png").read_bytes()[:8] == PNG_MAGIC
    assert not (run / "report").exists()
    assert report.runs[0].final_train_loss == 1.0  # the last round that reported one


def test_resumed_round_logged_twice_keeps_the_last(tmp_path: Path) -> None:
    run = make_run(
        tmp_path, "resumed", [round_line(2, 0.7), round_line(1, 0.9), round_line(2, 0.6)]
    )
    rounds = build_report([run]).runs[0].rounds
    assert [(r.round, r.train_loss) for r in rounds] == [(1, 0.9), (2, 0.6)]


def test_torn_last_line_is_skipped(tmp_path: Path) -> None:
    # The server appends a line per round; a crash mid-append leaves a partial last line.
    run = make_run(tmp_path, "torn", [round_line(1, 0.9)])
    rounds = run / "server" / "rounds.jsonl"
    rounds.write_text(rounds.read_text() + round_line(2, 0.8)[:25])
    assert [r.round for r in build_report([run]).runs[0].rounds] == [1]
    rounds.write_text(rounds.read_text() + "\n")  # terminated: not a torn append
    with pytest.raises(ReportError, match=r"rounds.jsonl:2: not valid JSON"):
        build_report([run])


def test_multi_run_summary(tmp_path: Path, run_a: Path) -> None:
    run_b = make_run(
        tmp_path,
        "run_b",
        [round_line(1, 0.8, success_rate=0.75), round_line(2, 0.7, success_rate=0.75)],
        config=LEROBOT_CONFIG,
        strategy="{name: fedprox, mu: 0.01}",
    )
    out = tmp_path / "cmp"
    report = build_report([run_a, run_b], out)
    lines = report.text.splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    assert header == [
        "run",
        "policy",
        "scope",
        "strategy",
        "codec",
        "clients",
        "rounds",
        "final train loss",
        "best val loss",
        "best success (round)",
        "total bytes",
    ]
    a = [c.strip() for c in lines[2].strip("|").split("|")]
    b = [c.strip() for c in lines[3].strip("|").split("|")]
    assert a == [
        "run_a",
        "numpy",
        "-",
        "fedavg",
        "bf16",
        "2",
        "4/4",
        "0.3000",
        "0.5500",
        "50.00% (r3)",
        "15.01 MB",
    ]
    assert b == [
        "run_b",
        "smolvla",
        "lora r64",
        "fedprox mu=0.01",
        "bf16",
        "8",
        "2/4",
        "0.7000",
        "-",
        "75.00% (r1)",
        "4.50 MB",
    ]
    assert (out / "summary.md").read_text() == report.text + "\n"
    assert (out / "curves.png").read_bytes()[:8] == PNG_MAGIC


def test_runs_under_different_codecs_side_by_side(tmp_path: Path, run_a: Path) -> None:
    """Each run names its codecs, and one plot sets their losses against the bytes they
    moved (rounds.jsonl bytes_up_wire + bytes_down_wire, summed round by round)."""
    lines = [round_line(1, 0.8, bytes_up_wire=400_000), round_line(2, None),
             round_line(3, 0.6, bytes_up_wire=500_000)]  # fmt: skip
    run_q = make_run(tmp_path, "run_q", lines, config=NUMPY_INT8_CONFIG)
    out = tmp_path / "cmp"
    report = build_report([run_a, run_q], out)
    codec = {r.split("|")[1].strip(): r.split("|")[5].strip() for r in report.text.splitlines()[2:]}
    assert codec == {
        "run_a": "bf16",
        "run_q": "up int8, block 256, error feedback; down nf4, block 64",
    }
    q = report.runs[1]
    # Round 2 reports no loss but its 3,002,000 bytes still count toward round 3's point.
    assert q.loss_by_bytes() == ([402_000, 402_000 + 3_002_000 + 502_000], [0.8, 0.6])
    assert report.runs[0].loss_by_bytes()[0] == [1_502_000, 4_504_000, 9_006_000, 15_008_000]
    png = out / LOSS_BYTES_PNG
    assert png in report.files and png.read_bytes()[:8] == PNG_MAGIC
    assert png.stat().st_size > 1000
    one = build_report([run_q]).text.splitlines()
    assert one[-1] == "codecs: up int8, block 256, error feedback; down nf4, block 64"


def test_report_command(run_a: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert report_command([str(run_a)], None) == 0
    captured = capsys.readouterr()
    assert "| round" in captured.out and "curves.png" in captured.err
    assert report_command([str(run_a / "nope")], None) == 2
    assert "not a run directory" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("lines", "message"),
    [
        (['{"round": 1'], r"rounds.jsonl:1: not valid JSON"),
        ([round_line(1, 0.5), "[1, 2]"], r"rounds.jsonl:2: expected a JSON object"),
        (['{"round": 1, "num_sites": 2}'], r"rounds.jsonl:1: missing key 'train_loss'"),
        (
            [round_line(1, 0.5, num_sites="two")],
            r"rounds.jsonl:1: num_sites is 'two'; expected an"
            r" integer",
        ),
        ([round_line(1, 0.5, round=True)], r"round is True; expected an integer"),
        ([round_line(1, 0.5, success_rate=97.5)], r"success_rate is 97.5; expected a fraction"),
        (
            [round_line(1, 0.5, train_loss="low")],
            r"train_loss is 'low'; expected a finite number or null",
        ),
    ],
)
def test_corrupt_rounds_name_the_file_and_line(
    tmp_path: Path, lines: list[str], message: str
) -> None:
    run = make_run(tmp_path, "bad", lines)
    with pytest.raises(ReportError, match=message):
        build_report([run])


def test_missing_files_are_named(tmp_path: Path, run_a: Path) -> None:
    (run_a / "server" / "rounds.jsonl").unlink()
    with pytest.raises(ReportError, match=r"cannot read .*server/rounds.jsonl"):
        build_report([run_a])
    (run_a / "config.yaml").unlink()
    with pytest.raises(ReportError, match=r"cannot read experiment config .*config.yaml"):
        build_report([run_a])
    with pytest.raises(ReportError, match="no run directories given"):
        build_report([])


def test_summary_json_optional_but_checked(run_a: Path) -> None:
    (run_a / "summary.json").write_text('{"status": "done"}')
    assert build_report([run_a]).runs[0].summary == {"status": "done"}
    (run_a / "summary.json").write_text("{broken")
    with pytest.raises(ReportError, match=r"summary.json: unreadable or not JSON"):
        build_report([run_a])
    (run_a / "summary.json").write_text("[]")
    with pytest.raises(ReportError, match=r"summary.json: expected a JSON object"):
        build_report([run_a])


def test_run_with_no_rounds_yet(tmp_path: Path) -> None:
    run = make_run(tmp_path, "fresh", [])
    report = build_report([run])
    assert report.files == (run / "report" / "rounds.md",)
    assert "0/4 rounds" in report.text
