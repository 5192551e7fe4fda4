"""`Client`: one object for both of the server's APIs, chosen by the URL's scheme.

`http://` / `https://` talk to the `/v1` HTTP API, `grpc://` / `grpcs://` to `geoattn.v1.PointCloudService`.
Both answer `predict` with the same `Prediction`; only gRPC offers scanner streams, and only gRPC says
how many patches the cloud took and how long each server stage ran (the HTTP API's binary answer has no
room for them).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from types import TracebackType
from urllib.parse import urlsplit

import numpy as np

from .errors import UnsupportedError
from .grpc_transport import GrpcTransport
from .http_transport import HttpTransport
from .prediction import Prediction, ScanResult
from .progress import ProgressCallback
from .request import DEFAULT_MODEL, DEFAULT_OUTPUTS, PointsLike, ScanFrame, build


class Client:
    """A geoattn server at `url`: `http://host:8080` or `grpc://host:50051` (`https`/`grpcs` for TLS).

    api_key: sent as `Authorization: Bearer <key>` (HTTP header or gRPC metadata) when the server runs
             with `--api-key`.
    timeout: seconds a unary call may take before the client gives up (None: wait as long as the server
             does; it stops at its own --request-timeout-s). Streams have no overall timeout.
    """

    def __init__(self, url: str, *, api_key: str | None = None, timeout: float | None = 600.0) -> None:
        parsed = urlsplit(url)
        self.url = url
        self._grpc: GrpcTransport | None = None
        self._http: HttpTransport | None = None
        if parsed.scheme in ("http", "https"):
            self._http = HttpTransport(parsed, api_key, timeout)
        elif parsed.scheme in ("grpc", "grpcs"):
            if not parsed.hostname or parsed.port is None:
                raise ValueError(f"a gRPC URL needs a host and a port: {url!r}")
            host = f"[{parsed.hostname}]" if ":" in parsed.hostname else parsed.hostname
            self._grpc = GrpcTransport(f"{host}:{parsed.port}", parsed.scheme == "grpcs", api_key, timeout)
        else:
            raise ValueError(f"unsupported URL scheme in {url!r}: use http://, https://, grpc:// or grpcs://")

    def predict(self, points: PointsLike, model: str = DEFAULT_MODEL,
                outputs: Iterable[str] | str = DEFAULT_OUTPUTS, orient: str = "none", *,
                viewpoint: Iterable[float] | None = None, rotations: int | None = None,
                refine: int | None = None, progress: ProgressCallback | None = None) -> Prediction:
        """Normals and/or sharp features for every point of `points`, an (N, 3) array-like.

        model:     `ga`, `dgcnn` or `pca` (the server's `/v1/models`).
        outputs:   any of `normals`, `sharp`; the others come back as None.
        orient:    `none` (sign as the model gives it), `consistent` (outward per connected component) or
                   `viewpoint` (towards `viewpoint=(x, y, z)`, the sensor).
        rotations: rotated passes of a learned model whose answers the server averages, 1 to 16 (more is
                   more accurate and costs as many times the inference); None: the server's default.
        refine:    passes of the server's feature-preserving filter over a learned model's normals, 0 to 8
                   (0: the networks' normals as they are); None: the server's default (`--refine-passes`).
        progress:  called with a `Progress` as the cloud goes up, while the server works, and as the
                   answer comes down.

        Raises a `GeoattnError` subclass naming the server's error kind (`InvalidInputError` for a
        non-finite coordinate, `AuthenticationError` for a missing key, ...).
        """
        request = build(points, model, outputs, orient, viewpoint, rotations, refine)
        transport = self._http or self._grpc
        assert transport is not None
        return transport.predict(request, progress)

    def stream_scan(self, frames: Iterable[PointsLike | ScanFrame], model: str = DEFAULT_MODEL,
                    outputs: Iterable[str] | str = DEFAULT_OUTPUTS, orient: str = "none", *,
                    viewpoint: Iterable[float] | None = None, rotations: int | None = None,
                    refine: int | None = None, scan_id: str | None = None,
                    accumulate: bool = True, raise_errors: bool = True) -> Iterator[ScanResult]:
        """Scanner mode over gRPC `PredictStream`: send frames as the scanner produces them, get one
        `ScanResult` per frame, in order, then (with `accumulate`) one `final` result for the whole scan.

        frames:       an iterable (a generator reading the scanner is fine) of (N_i, 3) array-likes, or
                      of `ScanFrame(points, viewpoint)` to orient each frame towards its sensor position.
        accumulate:   True: the frames form one scan, each answered with its neighbourhood drawn from
                      all the scan's points so far (it spans frames); False: each frame is an
                      independent cloud.
        scan_id:      the scan's name (default: a random one).
        raise_errors: True: a failed frame raises its typed error and ends the stream; False: it is
                      yielded as a `ScanResult` with `error` set, and the stream goes on (the server
                      leaves the frame's points out of the scan).

        The server reads frames only as fast as answers are taken, so a slow consumer slows the sender
        instead of queueing frames in memory. `frames` is iterated on gRPC's own thread while answers
        are read on the caller's; an exception it raises ends the stream and is raised here. Closing the
        returned iterator early cancels the call.
        """
        if self._grpc is None:
            raise UnsupportedError("unsupported", f"scanner streams need a grpc:// URL, not {self.url!r}")
        options = build(np.zeros((0, 3), np.float32), model, outputs, orient, viewpoint, rotations, refine)
        return self._grpc.stream_scan(frames, options, scan_id, accumulate, raise_errors)

    def close(self) -> None:
        """Close the gRPC channel (HTTP holds no connection between calls)."""
        if self._grpc is not None:
            self._grpc.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Client({self.url!r})"
