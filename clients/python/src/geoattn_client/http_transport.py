"""The HTTP `/v1` API: `POST /v1/predict` with the cloud as raw little-endian f32 and the answer as binary
PLY, so that neither direction goes through JSON (a 1M-point cloud is 12 MB each way instead of ~60 MB
of text to format and parse). A scanner file (E57, LAS/LAZ, PCD) goes up as its own bytes instead, and
its answer comes in the format `Accept` names.

Standard library only (`http.client`): it lets the body be written in chunks for upload progress and the
answer read in chunks for download progress, and adds no dependency. One connection per request keeps a
Client safe to share between threads.
"""

from __future__ import annotations

import http.client
import json
import socket
from urllib.parse import SplitResult, urlencode

import numpy as np

from . import ply
from .errors import GeoattnError, RequestTimeoutError, TransportError, error_for
from .prediction import Prediction
from .progress import ProgressCallback, report
from .request import PredictRequest

CHUNK = 1 << 20
PLY_MIME = "application/x-ply"


class HttpTransport:
    def __init__(self, url: SplitResult, api_key: str | None, timeout: float | None) -> None:
        if not url.hostname:
            raise ValueError(f"no host in {url.geturl()!r}")
        self._secure = url.scheme == "https"
        self._host = url.hostname
        self._port = url.port or (443 if self._secure else 80)
        self._prefix = url.path.rstrip("/")
        self._api_key = api_key
        self._timeout = timeout

    def _connection(self) -> http.client.HTTPConnection:
        cls = http.client.HTTPSConnection if self._secure else http.client.HTTPConnection
        return cls(self._host, self._port, timeout=self._timeout)

    def predict(self, request: PredictRequest, progress: ProgressCallback | None) -> Prediction:
        body = request.points.reshape(-1).view(np.uint8).data  # the array's own bytes, no copy
        meta, answer = self.post(request, body, "application/octet-stream", PLY_MIME, progress)
        return prediction_of(request, meta, answer)

    def post(self, request: PredictRequest, body: memoryview, content_type: str, accept: str,
             progress: ProgressCallback | None) -> tuple[http.client.HTTPMessage, bytes]:
        """`POST /v1/predict` of `body` (in `content_type`) with `request`'s options in the query string; the
        answer's headers and bytes (in `accept`'s format) once the status says it is one."""
        params = {"model": request.model, "outputs": ",".join(request.outputs), "orient": request.orient_param()}
        if request.rotations is not None:
            params["rotations"] = str(request.rotations)
        if request.refine is not None:
            params["refine"] = str(request.refine)
        query = urlencode(params)
        headers = {"Content-Type": content_type, "Accept": accept, "Content-Length": str(len(body))}
        if self._api_key is not None:
            headers["Authorization"] = f"Bearer {self._api_key}"
        conn = self._connection()
        try:
            status, meta, answer = self._exchange(conn, f"{self._prefix}/v1/predict?{query}", headers, body,
                                                  progress)
        except socket.timeout as e:
            raise RequestTimeoutError("client_timeout", f"no answer within {self._timeout} s: {e}") from None
        except OSError as e:
            raise TransportError("connection", f"{self._host}:{self._port}: {e}") from None
        finally:
            conn.close()
        if status != 200:
            raise _error(status, answer)
        return meta, answer

    def _exchange(self, conn: http.client.HTTPConnection, path: str, headers: dict[str, str], body: memoryview,
                  progress: ProgressCallback | None) -> tuple[int, http.client.HTTPMessage, bytes]:
        conn.putrequest("POST", path, skip_accept_encoding=True)
        for name, value in headers.items():
            conn.putheader(name, value)
        conn.endheaders()
        total = len(body)
        report(progress, "upload", 0, total)
        try:
            for start in range(0, total, CHUNK):
                conn.send(body[start:start + CHUNK])
                report(progress, "upload", min(start + CHUNK, total), total)
        except (BrokenPipeError, ConnectionResetError):
            # The server may answer before reading the whole body (a wrong key, a body over the limit)
            # and close its side: its answer is what to report, not the broken pipe.
            pass
        else:
            report(progress, "processing", 0, None)
        response = conn.getresponse()
        length = response.getheader("Content-Length")
        expected = int(length) if length and length.isdigit() else None
        chunks: list[bytes] = []
        received = 0
        report(progress, "download", 0, expected)
        while chunk := response.read(CHUNK):
            chunks.append(chunk)
            received += len(chunk)
            report(progress, "download", received, expected)
        return response.status, response.headers, b"".join(chunks)


def _error(status: int, body: bytes) -> GeoattnError:
    """The typed error of a non-200 answer: `{"error": {"kind", "message"}}` from geoattn, anything from a
    proxy in front of it."""
    kind: str | None = None
    message = body[:500].decode("utf-8", "replace") or http.client.responses.get(status, "")
    try:
        detail = json.loads(body)["error"]
        if isinstance(detail, dict):
            kind, message = detail.get("kind"), detail.get("message", message)
        elif isinstance(detail, str):
            message = detail
    except (ValueError, KeyError, TypeError):
        pass
    return error_for(kind, message, status=status)


def _server_timing(value: str | None) -> dict[str, float]:
    """`Server-Timing: tiling;dur=1.2, total;dur=3.4` -> {"tiling": 1.2, "total": 3.4} (milliseconds)."""
    timings: dict[str, float] = {}
    for entry in (value or "").split(","):
        name, _, params = entry.strip().partition(";")
        for param in params.split(";"):
            key, _, dur = param.strip().partition("=")
            if name and key == "dur":
                try:
                    timings[name] = float(dur)
                except ValueError:
                    pass
    return timings


def prediction_of(request: PredictRequest, meta: http.client.HTTPMessage, answer: bytes) -> Prediction:
    """The `Prediction` in a PLY answer (x, y, z in float or double, and a `scan` index, are not read)."""
    try:
        vertex = ply.decode(answer)
        normals = (np.stack([vertex["nx"], vertex["ny"], vertex["nz"]], axis=1).astype(np.float32)
                   if request.wants_normals else None)
        sharp = vertex["sharp"].astype(bool) if request.wants_sharp else None
        probability = vertex["sharp_probability"].astype(np.float32) if request.wants_sharp else None
        confidence = (vertex["orient_confidence"].astype(np.float32)
                      if request.wants_normals and request.orient != "none" else None)
    except (ply.PlyError, KeyError) as e:
        raise TransportError("unexpected_response", f"the answer is not the PLY asked for: {e}") from None
    # What the PLY body has no room for comes as headers (absent from servers that predate them).
    patches = meta.get("geoattn-patches")
    return Prediction(model=meta.get("geoattn-model") or request.model, normals=normals, sharp=sharp,
                      sharp_probability=probability, patches=int(patches) if patches and patches.isdigit() else None,
                      timings_ms=_server_timing(meta.get("server-timing")), orient_confidence=confidence)
