"""The federation's service, carrier-free: request messages and a Caller in, responses out.

Every rule of the service lives here: who a caller may act as, what a registrant may
declare, how many streams may be open and for how long, what an upload must satisfy.
Each method takes the request message (a download's one, an upload's stream) and the
:class:`~dvla.server.caller.Caller`, and returns the response or raises
``FederationError``: a typed refusal with its status code name and stable reason, counted
(``dvla_server_updates_rejected_total``) and logged (``request.rejected``) here, once,
whatever carried it. The gRPC servicer (``server/servicer.py``) and the push runtimes'
driver (``runtimes/push/server.py``) only carry requests to it and refusals back.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

from dvla.common.pipeline import BufferPool
from dvla.common.streams import scope_format, wire_dtype_of
from dvla.common.wire import header_to_pb, round_config_to_pb
from dvla.server.admission import Admission
from dvla.server.caller import Caller
from dvla.server.feature_stats import registrant_stats
from dvla.server.federation import Federation
from dvla.server.refusals import refusing
from dvla.server.register_rules import (
    label,
    registrant_manifest,
    registrant_plugins,
    registrant_shard,
)
from dvla.server.sites import FederationError
from dvla.server.streams import StreamGuard
from dvla.server.transfers import Transfers
from dvla.v1 import federation_pb2 as pb

_ACTION_TO_PB = {
    "WAIT": pb.ROUND_ACTION_WAIT,
    "TRAIN": pb.ROUND_ACTION_TRAIN,
    "DONE": pb.ROUND_ACTION_DONE,
    "UPLOAD_INITIAL": pb.ROUND_ACTION_UPLOAD_INITIAL,
    "UNMASK": pb.ROUND_ACTION_UNMASK,
}
# Upload chunks the server checks or queues at once, all streams together, each with
# its decode buffer (a stream still holds the one message it read while it waits). A
# stream alone uses at most 4 (one checked, two queued, one waiting for the queue), so
# two sites never wait for each other; with no bound, 32 streams could hold 128 chunks
# and a decode buffer each (32 sites at 10 M parameters with 8 MiB HTTP/2 windows:
# server peak RSS 808 MB, 594 MB with the pool).
UPLOAD_CHUNKS_IN_FLIGHT = 8


class FederationAPI:
    def __init__(
        self,
        fed: Federation,
        software_version: str,
        require_identity: bool = False,
        guard: StreamGuard | None = None,
        admission: Admission | None = None,
    ) -> None:
        self.fed = fed
        self.version = software_version
        # Who may act as which site (server/admission.py). The default holds a site only
        # to its certificate's id: under a push runtime the runtime admits the sites.
        self.admission = admission or Admission(require_identity)
        self.admission.on_revoke = self._put_out
        s = fed.exp.server
        # Started by whoever runs the server (its watchdog is a thread).
        self.guard = guard or StreamGuard(
            s.max_unidentified_streams,
            s.stream_first_message_s,
            s.stream_stall_s,
            lambda reason: fed.metrics.updates_rejected.labels(reason=reason).inc(),
        )
        buffers = BufferPool(UPLOAD_CHUNKS_IN_FLIGHT, fed.exp.transfer.chunk_size_bytes)
        self.transfers = Transfers(fed, self.guard, buffers, self.admission)

    def _put_out(self, site_id: str, err: FederationError) -> None:
        """A site the CRL now revokes: out of the federation, its streams cut."""
        self.fed.revoke(site_id, err)
        self.guard.cut(site_id, err.reason)

    # ---------------------------------------------------------------- unary
    def get_experiment(
        self, request: pb.GetExperimentRequest, caller: Caller
    ) -> pb.GetExperimentResponse:
        with refusing(self.fed.metrics, site=request.site_id):
            self.admission.check(caller, request.site_id)
        exp = self.fed.exp
        part = self.fed.partition
        return pb.GetExperimentResponse(
            experiment=exp.name,
            config_json=exp.canonical_json(),
            config_sha256=exp.config_hash(),
            partition_json=part.to_json() if part is not None else "",
        )

    def register(self, request: pb.RegisterRequest, caller: Caller) -> pb.RegisterResponse:
        with refusing(self.fed.metrics, site=request.site_id):
            self.admission.check(caller, request.site_id)
            want = self.fed.expected_tensors
            if want is not None and len(request.manifest) != want:
                raise FederationError(
                    "FAILED_PRECONDITION",
                    "manifest_mismatch",
                    f"site {request.site_id!r} is refused: its scope manifest lists "
                    f"{len(request.manifest)} tensors, the experiment's {want}",
                )
            manifest = registrant_manifest(request)
            info = self.fed.register(
                request.site_id,
                manifest,
                request.initial_sha256.hex(),
                label(request.software_version, "software_version"),
                label(request.backend, "backend"),
                request.supports_proximal,
                request.num_train_samples,
                registrant_shard(request),
                registrant_plugins(request),
                registrant_stats(request.feature_stats),
                bytes(request.secagg_public_key),
            )
        # The registrant's manifest is the federation's (checked above), also when no site
        # has seeded the scope yet and this one may not (another is its bootstrap site).
        fmt = scope_format(self.fed.exp.transfer, manifest, "delta")
        return pb.RegisterResponse(
            experiment=self.fed.exp.name,
            session_token=info["token"],
            upload_initial=info["upload_initial"],
            completed_rounds=info["completed_rounds"],
            total_rounds=self.fed.total_rounds,
            upload_format=header_to_pb(fmt, wire_dtype_of(self.fed.exp.transfer, "delta"), b""),
            heartbeat_interval_s=self.fed.exp.server.lease_s / 4,
        )

    def wait_round(self, request: pb.WaitRoundRequest, caller: Caller) -> pb.WaitRoundResponse:
        with refusing(self.fed.metrics, site=request.site_id):
            self.admission.check(caller, request.site_id)
            action, plan = self.fed.wait_round(
                request.site_id, request.session_token, request.after_round, request.max_wait_s
            )
        resp = pb.WaitRoundResponse(
            action=_ACTION_TO_PB[action], completed_rounds=self.fed.completed
        )
        if action == "UNMASK":
            ask = self.fed.unmask_request(request.site_id)
            if ask is None:  # answered meanwhile (a retry), or the unmasking ended
                resp.action = pb.ROUND_ACTION_WAIT
            else:
                resp.unmask.CopyFrom(ask)
        if plan is not None:
            resp.plan.CopyFrom(
                pb.RoundPlan(
                    round=plan.round,
                    local_steps=plan.local_steps,
                    # For sites of the previous version, which read only this field.
                    proximal_mu=float(plan.config.get("proximal_mu", 0.0)),
                    deadline_s=plan.deadline_s,
                    global_sha256=plan.global_sha256,
                    global_id=plan.global_id,
                    upload_committed_chunks=plan.upload_committed_chunks,
                    config=round_config_to_pb(plan.config),
                    normalizer=plan.normalizer,
                )
            )
            if plan.secagg is not None:
                resp.plan.secagg.CopyFrom(plan.secagg.to_pb())
        return resp

    def heartbeat(self, request: pb.HeartbeatRequest, caller: Caller) -> pb.HeartbeatResponse:
        with refusing(self.fed.metrics, site=request.site_id):
            self.admission.check(caller, request.site_id)
            is_open = self.fed.heartbeat(request.site_id, request.session_token, request.round)
        return pb.HeartbeatResponse(round_open=is_open)

    def unmask(self, request: pb.UnmaskReply, caller: Caller) -> pb.UnmaskAck:
        """A site's reveals for the round being unmasked (server/secagg.py)."""
        with refusing(self.fed.metrics, site=request.site_id, round=request.round):
            self.admission.check(caller, request.site_id)
            self.fed.unmask(request.site_id, request.session_token, request)
        return pb.UnmaskAck(accepted=True)

    # ---------------------------------------------------------------- streams
    def download(self, request: pb.DownloadRequest, caller: Caller) -> Iterator[Any]:
        """The round's broadcast, message by message (``server/transfers.py``); lazy: the
        stream takes its place among the open ones at the first ``next``."""
        return self.transfers.download(request, caller)

    def upload(self, requests: Iterable[Any], caller: Caller) -> pb.UploadResponse:
        """A site's upload stream, read to its end (``server/transfers.py``)."""
        return self.transfers.upload(requests, caller)
