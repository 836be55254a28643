"""The transfer windows' sizing (common/link_sizing.py): a path's RTT and rate, or the
server's sites, to a window within bounds."""

from __future__ import annotations

import json
import types

import grpc
import pytest

from dvla.client.transport import GrpcTransport, _Timed
from dvla.common.config import ExperimentConfig, parse_config
from dvla.common.link_sizing import (
    MAX_WINDOW_BYTES,
    MIN_UPLOAD_WINDOW_BYTES,
    MIN_WINDOW_BYTES,
    PathMeter,
    chunk_size_for,
    upload_window_for,
    window_for_path,
)

MiB = 1 << 20
GBIT = 1e9 / 8  # bytes per second


@pytest.mark.parametrize(
    ("rtt_s", "rate", "window"),
    [
        (0.040, GBIT, 16 * MiB),  # BDP 5 MB: two of them, 10 MB, round up to 16 MiB
        (0.002, 10 * GBIT, 8 * MiB),  # BDP 2.5 MB
        (0.080, GBIT / 10, MIN_WINDOW_BYTES),  # BDP 1 MB: the floor
        (0.0002, 2e9, MIN_WINDOW_BYTES),  # loopback
        (0.200, 10 * GBIT, MAX_WINDOW_BYTES),  # 250 MB of BDP: the ceiling
        (0.0, 0.0, MIN_WINDOW_BYTES),
    ],
)
def test_a_path_gets_two_bandwidth_delay_products_within_bounds(
    rtt_s: float, rate: float, window: int
) -> None:
    assert window_for_path(rtt_s, rate) == window


def test_the_bounds_are_the_callers() -> None:
    assert window_for_path(0.040, GBIT, lo=MiB, hi=64 * MiB) == 16 * MiB
    assert window_for_path(0.040, GBIT, lo=MiB, hi=8 * MiB) == 8 * MiB
    assert window_for_path(0.0, GBIT, lo=MiB, hi=8 * MiB) == MiB


@pytest.mark.parametrize(
    ("rtt_s", "rate", "message"),
    [(-0.1, GBIT, "rtt_s is -0.1"), (0.04, float("nan"), "rate_bytes_per_s is nan")],
)
def test_a_bad_measurement_is_refused(rtt_s: float, rate: float, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        window_for_path(rtt_s, rate)


def test_bounds_out_of_order_are_refused() -> None:
    with pytest.raises(ValueError, match="0 < min <= max"):
        window_for_path(0.04, GBIT, lo=8 * MiB, hi=4 * MiB)


@pytest.mark.parametrize(
    ("sites", "window"),
    [
        (1, 16 * MiB),
        (2, 16 * MiB),
        (3, 8 * MiB),
        (4, 8 * MiB),
        (5, 4 * MiB),
        (8, 4 * MiB),
        (16, 2 * MiB),
        (32, 1 * MiB),
        (1024, 1 * MiB),
    ],
)
def test_the_servers_upload_window_shares_its_budget(sites: int, window: int) -> None:
    assert upload_window_for(sites) == window
    # What all open uploads may buffer stays within the budget until the floor takes over.
    assert sites * window <= max(32 * MiB, sites * MIN_UPLOAD_WINDOW_BYTES)


def test_no_sites_is_refused() -> None:
    with pytest.raises(ValueError, match="sites is 0"):
        upload_window_for(0)


def test_the_meter_takes_the_smallest_round_trip_and_the_fastest_download() -> None:
    meter = PathMeter()
    assert meter.window() is None  # nothing measured yet
    for rtt in (0.055, 0.041, 0.090):  # the slower calls waited on the server
        meter.round_trip(rtt)
    assert meter.window() is None  # no download yet
    meter.download(8_000_000, 0.2)  # 40 MB/s: held back by the probe's small window
    assert meter.window() == 4 * MiB
    meter.download(12_000_000, 0.1)  # 120 MB/s
    meter.download(0, 0.0)  # nothing to learn from
    assert meter.rtt_s == 0.041 and meter.rate_bytes_per_s == 120e6
    assert meter.window() == 16 * MiB


def test_the_meter_forgets_old_downloads() -> None:
    meter = PathMeter()
    meter.round_trip(0.040)
    meter.download(12_000_000, 0.1)
    for _ in range(4):
        meter.download(1_000_000, 0.1)  # the path slowed down
    assert meter.window() == MIN_WINDOW_BYTES


class _Msg:
    def __init__(self, item: str, frame: bytes = b"") -> None:
        self.item = item
        self.chunk = types.SimpleNamespace(frame=frame)

    def WhichOneof(self, _group: str) -> str:  # protobuf's name
        return self.item


def test_a_download_is_timed_from_its_first_chunk_to_its_last() -> None:
    seen: list[tuple[int, float]] = []
    msgs = [_Msg("header"), *(_Msg("chunk", b"x" * n) for n in (7, 100, 50)), _Msg("trailer")]
    assert list(_Timed(lambda n, s: seen.append((n, s)))(msgs)) == msgs  # passed on as is
    # The first chunk may have waited on the round or the encode: its bytes do not count.
    assert [n for n, _ in seen] == [150] and seen[0][1] >= 0
    seen.clear()
    list(_Timed(lambda n, s: seen.append((n, s)))([_Msg("chunk", b"x"), _Msg("trailer")]))
    assert seen == []  # one chunk: no rate to learn


def test_a_site_redials_only_upwards_when_its_path_calls_for_a_larger_window() -> None:
    dialed: list[dict[str, int]] = []

    def dial(options: list[tuple[str, int]]) -> grpc.Channel:
        dialed.append(dict(options))
        return grpc.insecure_channel("127.0.0.1:9", options)

    transport = GrpcTransport(grpc.insecure_channel("127.0.0.1:9"))
    try:
        transport.meter.round_trip(0.040)
        transport.note_download(2_000_000, 0.1)  # not asked to adapt: the experiment's
        transport.adapt_download_window(dial)
        transport.note_download(2_000_000, 0.1)  # 20 MB/s: 4 MiB, the probe does as well
        assert dialed == [] and transport.download_window_bytes is None
        transport.note_download(6_000_000, 0.1)  # 60 MB/s: 4.8 MB of two BDPs
        transport.note_download(12_000_000, 0.1)  # 120 MB/s: 9.6 MB
        transport.note_download(1_000_000, 0.1)  # slower: no re-dial downwards
        assert [d["grpc.http2.lookahead_bytes"] for d in dialed] == [8 * MiB, 16 * MiB]
        assert all(d["grpc.http2.bdp_probe"] == 0 for d in dialed)
        assert transport.download_window_bytes == 16 * MiB
    finally:
        transport.close()


@pytest.mark.parametrize(
    ("sites", "chunk"),
    [(1, 4 * MiB), (2, 4 * MiB), (8, 4 * MiB), (9, 2 * MiB), (16, 2 * MiB), (17, MiB),
     (32, MiB), (1024, MiB)],
)  # fmt: skip
def test_the_chunk_size_shrinks_with_the_sites(sites: int, chunk: int) -> None:
    assert chunk_size_for(sites) == chunk


def _experiment(sites: int, **transfer: int) -> ExperimentConfig:
    return parse_config(
        {
            "name": "sized",
            "backend": {"name": "numpy", "shapes": [[1000]]},
            "data": {"partitioning": {"num_clients": sites}},
            "transfer": transfer,
        }
    )


def test_an_experiment_that_sets_no_chunk_size_gets_the_sized_one() -> None:
    assert _experiment(32).transfer.chunk_size_bytes == MiB
    assert _experiment(16).transfer.chunk_size_bytes == 2 * MiB
    # Set by hand, it is kept, whatever the sites.
    assert _experiment(32, chunk_size_bytes=4 * MiB).transfer.chunk_size_bytes == 4 * MiB
    # Up to 8 sites the experiment is the one it was with a fixed 4 MiB default: same hash.
    assert _experiment(8).config_hash() == _experiment(8, chunk_size_bytes=4 * MiB).config_hash()
    # The sized value travels in the dump: a site that parses the server's config cuts
    # its streams the same way, and the hash survives the round trip.
    exp = _experiment(32)
    again = parse_config(json.loads(exp.canonical_json()))
    assert again.transfer.chunk_size_bytes == MiB and again.config_hash() == exp.config_hash()
