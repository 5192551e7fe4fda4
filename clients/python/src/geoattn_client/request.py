"""A prediction request, checked and normalised once so that both transports send the same thing.

Only what the wire format itself needs is checked here (an (N, 3) array of floats, a parsable
orientation); everything else (finite coordinates, known model and outputs, size limits) is the server's
to judge, so the client never disagrees with the server about what is valid.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal, Union

import numpy as np
import numpy.typing as npt

from .errors import InvalidInputError

OrientMode = Literal["none", "consistent", "viewpoint", "sensor"]
Viewpoint = tuple[float, float, float]
# Anything numpy turns into an (N, 3) array of numbers: arrays, lists of triples, Open3D's Vector3dVector.
PointsLike = Union[npt.ArrayLike, Sequence[Sequence[float]]]

DEFAULT_MODEL = "ga"
DEFAULT_OUTPUTS: tuple[str, ...] = ("normals", "sharp")


@dataclass(frozen=True)
class PredictRequest:
    """points: (N, 3) little-endian float32, C-contiguous (its bytes are the raw f32 wire format)."""

    points: npt.NDArray[np.float32]
    model: str
    outputs: tuple[str, ...]
    orient: OrientMode
    viewpoint: Viewpoint | None
    # Rotated passes the server averages (1 to 16); None: the server's default.
    rotations: int | None = None
    # Passes of the server's filter over a learned model's normals (0 to 8); None: the server's default.
    refine: int | None = None

    @property
    def wants_normals(self) -> bool:
        return "normals" in self.outputs

    @property
    def wants_sharp(self) -> bool:
        return "sharp" in self.outputs

    def orient_param(self) -> str:
        """The orientation as the HTTP API's query parameter spells it."""
        if self.orient == "viewpoint":
            assert self.viewpoint is not None
            return "viewpoint:" + ",".join(repr(float(c)) for c in self.viewpoint)
        return self.orient


@dataclass(frozen=True)
class ScanFrame:
    """One frame of a scan: its points and, optionally, the sensor position it was taken from (the
    frame's normals are then oriented towards it, whatever `orient` the stream was given)."""

    points: PointsLike
    viewpoint: Viewpoint | None = None


def as_points(points: PointsLike, origin: npt.NDArray[np.float64] | None = None) -> npt.NDArray[np.float32]:
    """`points` less `origin` as an (N, 3) little-endian float32 array (a copy only when the input is one
    already and there is no origin to take off)."""
    try:
        array = np.asarray(points, dtype="<f4" if origin is None else np.float64)
    except (TypeError, ValueError) as e:
        raise InvalidInputError("wrong_shape", f"points must be an (N, 3) array of numbers: {e}") from None
    if array.ndim != 2 or array.shape[1] != 3:
        raise InvalidInputError("wrong_shape", f"points must have shape (N, 3), not {array.shape}")
    if origin is not None:
        array = (array - origin).astype("<f4")
    return np.ascontiguousarray(array)


def far_origin(points: PointsLike) -> npt.NDArray[np.float64]:
    """What is taken off every coordinate before it goes as float32: on each axis where the first point lies
    beyond 1 km, its position in whole metres (as the server reads a file less an origin of its own); 0
    elsewhere. float32 keeps 7 digits: a UTM northing of 6.7e6 m would be sent in steps of half a metre. The
    normals and labels do not change under the shift, and a viewpoint is shifted with the points."""
    try:
        array = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        return np.zeros(3)
    if array.ndim != 2 or array.shape[1] != 3 or len(array) == 0:
        return np.zeros(3)
    first = array[0]
    return np.where(np.isfinite(first) & (np.abs(first) > 1024.0), np.round(first), 0.0)


def shifted(viewpoint: Viewpoint | None, origin: npt.NDArray[np.float64]) -> Viewpoint | None:
    """A viewpoint in the frame of points sent less `origin`."""
    if viewpoint is None:
        return None
    x, y, z = (float(c - o) for c, o in zip(viewpoint, origin))
    return (x, y, z)


def parse_orient(orient: str, viewpoint: Iterable[float] | None) -> tuple[OrientMode, Viewpoint | None]:
    """`orient` is "none", "consistent", "viewpoint" (with `viewpoint=(x, y, z)`), "viewpoint:x,y,z" or "sensor"
    (towards each scan's own sensor, which only a scanner file sent whole says: `Client.predict_file`)."""
    text = orient.strip().lower()
    if text.startswith("viewpoint:"):
        if viewpoint is not None:
            raise InvalidInputError("invalid_parameter", "give the viewpoint in `orient` or in `viewpoint`, not both")
        viewpoint = [float(c) for c in text.split(":", 1)[1].split(",")]
        text = "viewpoint"
    if text in ("none", "consistent", "sensor"):
        if viewpoint is not None:
            raise InvalidInputError("invalid_parameter", f"`viewpoint` needs orient='viewpoint', not {orient!r}")
        return text, None  # type: ignore[return-value]
    if text == "viewpoint":
        if viewpoint is None:
            raise InvalidInputError("invalid_parameter", "orient='viewpoint' needs viewpoint=(x, y, z)")
        v = tuple(float(c) for c in viewpoint)
        if len(v) != 3:
            raise InvalidInputError("invalid_parameter", f"a viewpoint has three coordinates, not {len(v)}")
        return "viewpoint", (v[0], v[1], v[2])
    raise InvalidInputError("invalid_parameter",
                            f"orient must be none, consistent, viewpoint or sensor, not {orient!r}")


def check_rotations(rotations: int | None) -> int | None:
    """`rotations` as the wire carries it: a whole number (gRPC's field is unsigned, its 0 the server's
    default, so a count below 1 cannot be sent there and is refused here for both transports)."""
    return _wire_count("rotations", rotations, 1)


def check_refine(refine: int | None) -> int | None:
    """`refine` as the wire carries it: a whole number (gRPC's field is unsigned; the server checks the range)."""
    return _wire_count("refine", refine, 0)


def _wire_count(name: str, value: int | None, minimum: int) -> int | None:
    """`value` checked to be a whole number from `minimum` that a uint32 field holds; None stays None."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise InvalidInputError("invalid_parameter", f"{name} must be a whole number, not {value!r}")
    if value < minimum or value > 0xFFFF_FFFF:
        raise InvalidInputError("invalid_parameter", f"{name}: {value}: expected a whole number from {minimum}")
    return int(value)


def build(points: PointsLike, model: str, outputs: Iterable[str] | str, orient: str,
          viewpoint: Iterable[float] | None, rotations: int | None = None,
          refine: int | None = None) -> PredictRequest:
    # "normals,sharp" as the HTTP query spells it, or a list.
    names = tuple(o.strip() for o in (outputs.split(",") if isinstance(outputs, str) else outputs))
    if not names:
        raise InvalidInputError("invalid_parameter", "ask for at least one of the outputs normals, sharp")
    mode, vp = parse_orient(orient, viewpoint)
    origin = far_origin(points)
    return PredictRequest(as_points(points, origin), model, names, mode, shifted(vp, origin), check_rotations(rotations),
                          check_refine(refine))
