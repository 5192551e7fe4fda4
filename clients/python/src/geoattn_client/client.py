"""`Client`: one object for both of the server's APIs, chosen by the URL's scheme.

`http://` / `https://` talk to the `/v1` HTTP API, `grpc://` / `grpcs://` to `geoattn.v1.PointCloudService`.
Both answer `predict` with the same `Prediction`; only gRPC offers scanner streams, and only HTTP takes a
scanner file (E57, LAS/LAZ, PCD) whole, keeping everything in it (`predict_file`).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Literal, overload
from urllib.parse import urlsplit

import numpy as np

from . import ply
from .errors import UnsupportedError
from .files import PathLike, media_type
from .grpc_transport import GrpcTransport, check_orient
from .http_transport import HttpTransport, prediction_of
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
                   `viewpoint` (towards `viewpoint=(x, y, z)`, the sensor). (`sensor` needs a scanner file:
                   `predict_file`.)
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

    @overload
    def predict_file(self, path: PathLike, out_path: PathLike | None = ..., *, model: str = ...,
                     outputs: Iterable[str] | str = ..., orient: str = ..., viewpoint: Iterable[float] | None = ...,
                     rotations: int | None = ..., refine: int | None = ..., progress: ProgressCallback | None = ...,
                     prediction: Literal[True] = ...) -> Prediction: ...

    @overload
    def predict_file(self, path: PathLike, out_path: PathLike, *, model: str = ...,
                     outputs: Iterable[str] | str = ..., orient: str = ..., viewpoint: Iterable[float] | None = ...,
                     rotations: int | None = ..., refine: int | None = ..., progress: ProgressCallback | None = ...,
                     prediction: Literal[False]) -> None: ...

    def predict_file(self, path: PathLike, out_path: PathLike | None = None, *, model: str = DEFAULT_MODEL,
                     outputs: Iterable[str] | str = DEFAULT_OUTPUTS, orient: str = "none",
                     viewpoint: Iterable[float] | None = None, rotations: int | None = None,
                     refine: int | None = None, progress: ProgressCallback | None = None,
                     prediction: bool = True) -> Prediction | None:
        """Predict for the cloud in the file at `path`, sent as it is, and write the server's answer file to
        `out_path`: the input with everything it held kept and the predictions added.

        path:       a scanner file, `.e57`, `.las`, `.laz` or `.pcd` (or a `.ply`, `.npy`, `.xyz`/`.txt`/`.pts`):
                    its bytes go up as they are, with its media type, and the server reads it. The client needs
                    none of the optional readers for this.
        out_path:   where to write the answer, in the format its extension names (`.e57`, `.las`, `.laz`,
                    `.pcd`, `.ply`). In the input's own format (`scan.e57` -> `scan.geoattn.e57`) it is the
                    input file with every scan, pose, field, header and extra dimension kept and the
                    predictions added: E57 `nor:normalX/Y/Z` and `geoattn:sharp`, `geoattn:sharpProbability`,
                    `geoattn:orientConfidence` in each scan; LAS/LAZ extra-byte dimensions `NormalX/Y/Z`,
                    `Sharp`, `SharpProbability`, `OrientConfidence`; PCD fields `normal_x normal_y normal_z
                    sharp sharp_probability orient_confidence`. In another format, a new file of positions and
                    predictions. None: write nothing.
        orient:     as for `predict`, and `sensor`: each normal towards the sensor of its scan (an E57's scan
                    poses, a PCD's VIEWPOINT; a file without them is refused with `InvalidInputError`).
        prediction: False (with an `out_path`): only write the file and return None, one request.
        The other options are `predict`'s; `progress` is called for each request made.

        Returns the `Prediction`, rows in the order of `read_cloud(path)`'s points: an E57's scans one after
        the other, points it marks invalid left out (so there may be fewer rows than the file has records),
        a PCD's points with a non-finite coordinate left out.

        How: the `Prediction` comes from an answer in binary PLY (`Accept: application/x-ply`), which the
        client reads with numpy alone, whatever the file's format. An `out_path` in another format than
        PLY takes a second request for its file, so the file goes up twice and the server predicts twice:
        free for `pca`, twice the time for a learned model on a large scan. Pass `prediction=False` when the
        file is all you need. (Reading the predictions back out of an E57/LAS/PCD answer instead would need
        the optional readers for every call, and invalid E57 points kept in the file would have to be told
        apart.)

        Over gRPC (`grpc://`) it is one call whatever `out_path` is: the answer carries the predictions and the
        file together (`PredictRequest.file` / `answer_file_type`).
        """
        if self._http is None:
            assert self._grpc is not None
            options = build(np.zeros((0, 3), np.float32), model, outputs, orient, viewpoint, rotations, refine)
            answer_type = media_type(out_path, answer=True) if out_path is not None else None
            found, file = self._grpc.predict_file(options, Path(path).read_bytes(), media_type(path), answer_type,
                                                  progress)
            if out_path is not None and file is not None:
                Path(out_path).write_bytes(file)
            return found if prediction else None
        if out_path is None and not prediction:
            raise ValueError("predict_file(prediction=False) needs an out_path: there would be nothing to do")
        content_type = media_type(path)
        accept = media_type(out_path, answer=True) if out_path is not None else ply.MEDIA_TYPE
        options = build(np.zeros((0, 3), np.float32), model, outputs, orient, viewpoint, rotations, refine)
        body = memoryview(Path(path).read_bytes())
        if out_path is not None:
            meta, answer = self._http.post(options, body, content_type, accept, progress)
            Path(out_path).write_bytes(answer)
            if not prediction:
                return None
            if accept == ply.MEDIA_TYPE:
                return prediction_of(options, meta, answer)
        meta, answer = self._http.post(options, body, content_type, ply.MEDIA_TYPE, progress)
        return prediction_of(options, meta, answer)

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
        check_orient(options)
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
