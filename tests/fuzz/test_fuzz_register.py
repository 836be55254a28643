"""Fuzz: what a registrant declares. The manifest, labels, counts and ids are refused
with a FederationError (a stable reason, a bounded message) or accepted; nothing else."""

from __future__ import annotations

from hypothesis import example, given
from hypothesis import strategies as st

from dvla.common.tensors import Manifest, TensorSpec
from dvla.server.register_rules import registrant_manifest
from dvla.server.scope import ExpectedScope
from dvla.server.sites import FederationError, check_site_id
from dvla.server.upload_rules import check_metrics, check_sample_count
from dvla.v1 import federation_pb2 as pb

DIM = st.one_of(st.integers(0, 8), st.integers(0, 2**63 - 1))
SPEC = st.builds(
    pb.TensorSpec,
    name=st.text(max_size=40),
    shape=st.lists(DIM, max_size=10),
    dtype=st.integers(0, 4),
)
KNOWN = Manifest.of([TensorSpec("t000", (4, 2), "float32"), TensorSpec("t001", (2,), "float32")])
SCOPE = ExpectedScope("pinned", None, KNOWN.digest(), 2, 10, "ab" * 32)


def _refused(err: FederationError) -> None:
    assert err.reason and err.code in ("INVALID_ARGUMENT", "FAILED_PRECONDITION", "UNAVAILABLE")
    assert len(str(err)) < 1200


@given(st.lists(SPEC, max_size=20))
@example([pb.TensorSpec(name="w", shape=[10**6, 10**6], dtype=1)])
@example([pb.TensorSpec(name="w", shape=[2**62, 2**62], dtype=1)])
@example([pb.TensorSpec(name="w", shape=[1], dtype=1)] * 2)
def test_manifests_are_validated_or_refused(specs: list[pb.TensorSpec]) -> None:
    try:
        m = registrant_manifest(pb.RegisterRequest(manifest=specs))
    except FederationError as err:
        _refused(err)
        return
    assert 0 < len(m) <= 20 and m.numel >= 0
    try:
        SCOPE.check(m, "cd" * 32, "site-a")
    except FederationError as err:
        _refused(err)


@given(st.text(max_size=200))
@example("site-0\n")
@example("x" * 100_000)
def test_site_ids_are_exact(site_id: str) -> None:
    try:
        check_site_id(site_id)
    except FederationError as err:
        _refused(err)
        return
    assert 1 <= len(site_id) <= 64 and site_id.isascii() and "\n" not in site_id


@given(
    st.dictionaries(st.text(max_size=80), st.floats(allow_nan=True), max_size=40),
    st.integers(0, 2**64 - 1),
    st.integers(0, 2**64 - 1),
)
def test_upload_metadata_is_validated(metrics: dict[str, float], n: int, e: int) -> None:
    for check in (lambda: check_metrics(metrics), lambda: check_sample_count(n, e)):
        try:
            check()
        except FederationError as err:
            _refused(err)
