"""The gRPC `geoattn.v1.PointCloudService` API: unary `Predict` and the bidirectional `PredictStream` that
scanners use.

Clouds go as `points_f32le` (the array's own bytes, no per-float encoding). Answers come as packed
repeated floats. Errors carry their kind in the `geoattn-error-kind` trailer (unary) or in
`FrameResult.error` (streams).
"""

from __future__ import annotations

import dataclasses

import uuid
from collections.abc import Iterable, Iterator

import grpc
import numpy as np

from ._proto.geoattn.v1 import pointcloud_pb2 as pb
from ._proto.geoattn.v1 import pointcloud_pb2_grpc as pb_grpc
from .errors import GeoattnError, InvalidInputError, error_for
from .prediction import Prediction, ScanResult
from .progress import ProgressCallback, report
from .request import PointsLike, PredictRequest, ScanFrame, as_points, far_origin, parse_orient, shifted

_ORIENT = {"none": pb.ORIENTATION_NONE, "consistent": pb.ORIENTATION_CONSISTENT,
           "viewpoint": pb.ORIENTATION_VIEWPOINT, "sensor": pb.ORIENTATION_SENSOR}
_TIMINGS = ("decode", "tiling", "queue", "inference", "merge", "orient", "total")
KIND_TRAILER = "geoattn-error-kind"


class GrpcTransport:
    def __init__(self, target: str, secure: bool, api_key: str | None, timeout: float | None) -> None:
        # The server enforces its own --grpc-max-message-bytes and says so; the client adds no lower limit.
        options = [("grpc.max_send_message_length", -1), ("grpc.max_receive_message_length", -1)]
        if secure:
            self._channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(), options=options)
        else:
            self._channel = grpc.insecure_channel(target, options=options)
        self._stub = pb_grpc.PointCloudServiceStub(self._channel)  # type: ignore[no-untyped-call]
        self._metadata = (("authorization", f"Bearer {api_key}"),) if api_key is not None else ()
        self._timeout = timeout

    def close(self) -> None:
        self._channel.close()

    def predict(self, request: PredictRequest, progress: ProgressCallback | None) -> Prediction:
        check_orient(request)
        return _prediction(self._predict(_message(request.points, request), progress), request)

    def _predict(self, message: pb.PredictRequest, progress: ProgressCallback | None) -> pb.PredictResponse:
        """One `Predict` call, its progress reported (a message goes whole: upload, processing, download)."""
        report(progress, "upload", 0, message.ByteSize())
        try:
            answer: pb.PredictResponse = self._stub.Predict(message, metadata=self._metadata, timeout=self._timeout)
        except grpc.RpcError as e:
            raise rpc_error(e) from None
        report(progress, "processing", 0, None)
        received = answer.ByteSize()
        report(progress, "download", received, received)
        return answer

    def stream_scan(self, frames: Iterable[PointsLike | ScanFrame], request: PredictRequest,
                    scan_id: str | None, accumulate: bool, raise_errors: bool) -> Iterator[ScanResult]:
        """`request` holds the options (its points are unused); see `Client.stream_scan`."""
        scan = scan_id if scan_id is not None else (uuid.uuid4().hex if accumulate else "")
        failure: list[Exception] = []
        calls: list[grpc.Future] = []

        def outbound() -> Iterator[pb.Frame]:
            # gRPC pulls this from its own thread: an exception here (a bad frame, the caller's iterator
            # failing) would only cancel the call, so it is kept and raised in the caller's thread, and
            # the call cancelled here rather than by gRPC (which would log it as its own error).
            try:
                # One origin for the whole stream, the first frame's: a scan's frames are one cloud.
                origin = None
                for index, frame in enumerate(frames):
                    points, viewpoint = (frame.points, frame.viewpoint) if isinstance(frame, ScanFrame) else (frame, None)
                    if origin is None:
                        origin = far_origin(points)
                    options = request
                    if viewpoint is not None:
                        mode, vp = parse_orient("viewpoint", viewpoint)
                        options = dataclasses.replace(request, orient=mode, viewpoint=shifted(vp, origin))
                    message = _message(as_points(points, origin), options)
                    yield pb.Frame(id=index, request=message, scan_id=scan, accumulate=accumulate)
            except Exception as e:  # not GeneratorExit: that is gRPC closing the iterator when the call ends
                failure.append(e)
                if not calls:
                    raise  # the call is not known yet: gRPC cancels it
                calls[0].cancel()

        call = self._stub.PredictStream(outbound(), metadata=self._metadata)
        calls.append(call)
        try:
            for answer in call:
                result = _scan_result(answer, request)
                if result.error is not None and raise_errors:
                    raise result.error
                yield result
        except grpc.RpcError as e:
            if failure:
                raise failure[0] from None
            raise rpc_error(e) from None
        finally:
            call.cancel()
        if failure:
            raise failure[0]

    def predict_file(self, request: PredictRequest, body: bytes, content_type: str, answer_type: str | None,
                     progress: ProgressCallback | None) -> tuple[Prediction, bytes | None]:
        """One `Predict` of a file sent whole: the prediction, and the answer file when `answer_type` names one."""
        message = _message(request.points, request)
        message.points_f32le = b""
        message.file = body
        message.file_type = content_type
        message.answer_file_type = answer_type or ""
        answer = self._predict(message, progress)
        return _prediction(answer, request), (answer.file if answer_type else None)


def check_orient(request: PredictRequest) -> None:
    """Refuse `orient="sensor"` for raw points before any call: they come with no sensor positions (the server
    refuses them alike); a scanner file sent whole with `predict_file` carries them."""
    if request.orient == "sensor":
        raise InvalidInputError(
            "invalid_parameter",
            "orient='sensor' needs the sensor positions a scanner file carries (an E57's scan poses, a PCD's "
            "VIEWPOINT), and raw points have none: send the file with predict_file, or give the sensor's "
            "position with orient='viewpoint' (ScanFrame.viewpoint on streams)")


def _message(points: np.ndarray, request: PredictRequest) -> pb.PredictRequest:
    message = pb.PredictRequest(points_f32le=points.tobytes(), model=request.model, outputs=list(request.outputs),
                                orient=_ORIENT[request.orient], rotations=request.rotations or 0)
    if request.refine is not None:
        message.refine = request.refine
    if request.viewpoint is not None:
        x, y, z = request.viewpoint
        message.viewpoint.CopyFrom(pb.Vec3(x=x, y=y, z=z))
    return message


def _prediction(answer: pb.PredictResponse, request: PredictRequest) -> Prediction:
    normals = np.array(answer.normals, dtype=np.float32).reshape(-1, 3) if request.wants_normals else None
    sharp = np.array(answer.sharp, dtype=bool) if request.wants_sharp else None
    probability = np.array(answer.sharp_probability, dtype=np.float32) if request.wants_sharp else None
    confidence = (np.array(answer.orient_confidence, dtype=np.float32)
                  if request.wants_normals and request.orient != "none" else None)
    timings = {name: getattr(answer.timings, name) for name in _TIMINGS} if answer.HasField("timings") else {}
    return Prediction(model=answer.model, normals=normals, sharp=sharp, sharp_probability=probability,
                      patches=int(answer.patches), timings_ms=timings, orient_confidence=confidence)


def _scan_result(answer: pb.FrameResult, request: PredictRequest) -> ScanResult:
    index = None if answer.final else int(answer.id)
    if answer.HasField("error"):
        error = error_for(answer.error.kind, answer.error.message, code=answer.error.code or None)
        return ScanResult(index, answer.final, None, int(answer.context_points), answer.scan_id, error)
    return ScanResult(index, answer.final, _prediction(answer.result, request), int(answer.context_points),
                      answer.scan_id)


def rpc_error(e: grpc.RpcError) -> GeoattnError:
    """The typed error of a failed call, with the kind from the server's trailer when it sent one."""
    code = e.code() if isinstance(e, grpc.Call) else None
    trailers = e.trailing_metadata() if isinstance(e, grpc.Call) else None
    kind = next((v for k, v in (trailers or ()) if k == KIND_TRAILER), None)
    details = e.details() if isinstance(e, grpc.Call) else str(e)
    name = code.name if code is not None else "UNKNOWN"
    if kind is None and code == grpc.StatusCode.UNAVAILABLE:
        kind = "connection"  # no geoattn server answered (refused, reset, DNS)
    if kind is None and name == "RESOURCE_EXHAUSTED" and "message" in (details or "").lower():
        kind = "message_too_large"  # the gRPC library's own limit, not a geoattn queue
    return error_for(kind if isinstance(kind, str) else None, details or name, code=name)
