"""The gRPC servicer: a Caller from each call's context, the API's refusals as statuses.

Every rule lives in the carrier-free API (``server/api.py``), which also counts and logs
each refusal; a call here is translated there and back: the request goes to the API with
the call's peer, client certificate CN and control, and a ``FederationError`` comes back
as ``context.abort`` with its status code, its bounded message and the ``dvla-reason``
trailer sites decide on.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import grpc

from dvla.common.tls import peer_certificate, peer_common_name
from dvla.common.wire import REASON_KEY
from dvla.server.admission import Admission
from dvla.server.api import FederationAPI
from dvla.server.caller import Caller
from dvla.server.federation import Federation
from dvla.server.refusals import status_message
from dvla.server.sites import FederationError
from dvla.server.streams import StreamGuard
from dvla.v1 import federation_pb2_grpc as pb_grpc


def _caller(context: grpc.ServicerContext) -> Caller:
    # A request stream raises grpc.RpcError once its site went away mid-stream.
    return Caller(
        context.peer(),
        peer_common_name(context),
        context,
        gone=(grpc.RpcError,),
        certificate=peer_certificate(context),
    )


def _abort(context: grpc.ServicerContext, err: FederationError) -> None:
    """Answer with ``err`` (context.abort raises: the handler ends here)."""
    # The reason label travels in the trailers: sites decide on it, not on the text.
    context.set_trailing_metadata(((REASON_KEY, err.reason),))
    context.abort(grpc.StatusCode[err.code], status_message(err))


class FederationServicer(pb_grpc.FederationServicer):
    def __init__(
        self,
        fed: Federation,
        software_version: str,
        require_identity: bool = False,
        guard: StreamGuard | None = None,
        admission: Admission | None = None,
    ) -> None:
        self.api = FederationAPI(fed, software_version, require_identity, guard, admission)
        self.guard = self.api.guard  # its watchdog is started by whoever serves

    def GetExperiment(self, request, context):  # type: ignore[no-untyped-def]
        try:
            return self.api.get_experiment(request, _caller(context))
        except FederationError as err:
            _abort(context, err)

    def Register(self, request, context):  # type: ignore[no-untyped-def]
        try:
            return self.api.register(request, _caller(context))
        except FederationError as err:
            _abort(context, err)

    def WaitRound(self, request, context):  # type: ignore[no-untyped-def]
        try:
            return self.api.wait_round(request, _caller(context))
        except FederationError as err:
            _abort(context, err)

    def Heartbeat(self, request, context):  # type: ignore[no-untyped-def]
        try:
            return self.api.heartbeat(request, _caller(context))
        except FederationError as err:
            _abort(context, err)

    def Download(self, request, context) -> Iterator[Any]:  # type: ignore[no-untyped-def]
        try:
            yield from self.api.download(request, _caller(context))
        except FederationError as err:
            _abort(context, err)

    def Upload(self, request_iterator, context):  # type: ignore[no-untyped-def]
        try:
            return self.api.upload(request_iterator, _caller(context))
        except FederationError as err:
            _abort(context, err)

    def Unmask(self, request, context):  # type: ignore[no-untyped-def]
        try:
            return self.api.unmask(request, _caller(context))
        except FederationError as err:
            _abort(context, err)
