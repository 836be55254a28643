"""How a push runtime's scope is cut into messages (runtimes/push/parts.py): windows within
the budget that never cut a protocol message, a spool read back window by window as it was
written, and the budget's bounds."""

from __future__ import annotations

from pathlib import Path

import pytest

from dvla.runtimes.push import parts
from dvla.runtimes.push import tasks as T


def _windows(tmp: Path, msgs: list[bytes], budget: int) -> list[list[bytes]]:
    path = tmp / "spool"
    parts.write(path, msgs)
    out, offset = [], 0
    while True:
        window, nxt = parts.read(path, offset, budget)
        out.append(window)
        if nxt is None:
            return out
        offset = nxt


def test_a_stream_within_the_budget_is_one_window(tmp_path: Path) -> None:
    msgs = [b"a" * 10, b"b" * 20, b"c" * 5]
    assert _windows(tmp_path, msgs, 35) == [msgs]
    assert _windows(tmp_path, msgs, 1 << 30) == [msgs]


def test_windows_stay_within_the_budget_and_keep_every_message_whole(tmp_path: Path) -> None:
    msgs = [bytes([i]) * n for i, n in enumerate([10, 20, 5, 30, 1, 1])]
    got = _windows(tmp_path, msgs, 30)
    assert got == [msgs[0:2], msgs[2:3], msgs[3:4], msgs[4:6]]
    assert all(sum(map(len, w)) <= 30 for w in got)


def test_a_message_over_the_budget_travels_alone(tmp_path: Path) -> None:
    msgs = [b"x" * 3, b"y" * 100, b"z" * 3]
    assert _windows(tmp_path, msgs, 10) == [[msgs[0]], [msgs[1]], [msgs[2]]]


def test_a_spool_reads_back_in_windows_from_each_offset(tmp_path: Path) -> None:
    msgs = [bytes([i]) * n for i, n in enumerate([7, 0, 12, 3, 40, 9])]
    path = tmp_path / "spool"
    assert parts.write(path, iter(msgs)) == sum(len(m) + 8 for m in msgs)
    got, offset = [], 0
    while True:
        window, nxt = parts.read(path, offset, 15)
        assert window and (len(window) == 1 or sum(map(len, window)) <= 15)
        got += window
        if nxt is None:
            break
        offset = nxt
    assert got == msgs
    assert parts.read(path) == (msgs, None)
    assert list(parts.iterate([path, path])) == msgs + msgs


def test_a_cut_spool_says_where(tmp_path: Path) -> None:
    path = tmp_path / "spool"
    parts.write(path, [b"abcdef"])
    path.write_bytes(path.read_bytes()[:-2])
    with pytest.raises(ValueError, match="cut short"):
        parts.read(path)
    with pytest.raises(ValueError, match="cut short"):
        list(parts.iterate([path]))


def test_the_budget_comes_from_the_environment_within_flowers_cap(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv(parts.ENV, raising=False)
    assert parts.message_budget() == parts.DEFAULT_MESSAGE_BYTES < 2 << 30
    monkeypatch.setenv(parts.ENV, "4096")
    assert parts.message_budget() == 4096
    assert parts.message_budget(1) == 1
    for bad in ("0", str(2 << 30), "lots"):
        monkeypatch.setenv(parts.ENV, bad)
        with pytest.raises(ValueError, match=parts.ENV if bad == "lots" else "valid: 1.."):
            parts.message_budget()


def test_a_simulation_sizes_its_windows_from_the_sites_a_deployment_keeps_the_default(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv(parts.ENV, raising=False)
    MiB = 1 << 20
    # Six copies of every site's window within 768 MiB, a power of two, 4..256 MiB.
    want = {1: 128 * MiB, 2: 64 * MiB, 3: 32 * MiB, 8: 16 * MiB, 16: 8 * MiB, 32: 4 * MiB}
    for sites, size in {**want, 1000: 4 * MiB}.items():
        assert parts.sized_budget(sites) == size
        assert parts.message_budget(sites=sites, simulation=True) == size
        assert parts.message_budget(sites=sites) == parts.DEFAULT_MESSAGE_BYTES
    for sites in (1, 2, 3, 8, 16):  # within the share wherever the floor does not bind
        assert parts.WINDOW_COPIES * sites * parts.sized_budget(sites) <= (768 * MiB)
    # What the user sets wins under either runtime.
    assert parts.message_budget(4096, sites=2, simulation=True) == 4096
    monkeypatch.setenv(parts.ENV, str(300 * MiB))
    assert parts.message_budget(sites=2, simulation=True) == 300 * MiB
    with pytest.raises(ValueError, match="valid: >= 1"):
        parts.sized_budget(0)


def test_part_ids_are_file_name_safe() -> None:
    assert parts.check_id(b"r3-0a1b", "download-id") == "r3-0a1b"
    for bad in (b"", b"../x", b"a/b", b"x" * 65):
        with pytest.raises(ValueError, match="download-id"):
            parts.check_id(bad, "download-id")


def test_number_entries_round_trip_and_refuse_other_lengths() -> None:
    task: T.Task = {"part": T.num(5), "bad": b"\x01"}
    assert T.number(T.unpack(T.pack(task)), "part") == 5
    with pytest.raises(ValueError, match="U64"):
        T.number(task, "bad")
    with pytest.raises(ValueError, match="lacks its 'offset'"):
        T.number(task, "offset")
