"""Clouds on disk: read the formats the server accepts (PLY, XYZ text, NPY, and the scanner files E57, LAS/LAZ and
PCD), write predictions as PLY, and name each file's media type for sending it whole."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import numpy.typing as npt

from . import ply, scanner
from .prediction import Prediction
from .request import as_points

PathLike = str | os.PathLike[str]

_XYZ = (".xyz", ".txt", ".pts", ".csv")

# The files the server reads as they are, by extension (`Content-Type`): its own list, less JSON and raw f32,
# which have no file format of their own. CSV is not among them: the server's XYZ reader splits on blanks.
SENT_AS = {".ply": ply.MEDIA_TYPE, ".npy": "application/x-npy", ".xyz": "text/plain", ".txt": "text/plain",
           ".pts": "text/plain", **scanner.MEDIA_TYPES}
# The files the server writes (`Accept`): PLY and the scanner formats.
ANSWERED_AS = {".ply": ply.MEDIA_TYPE, **scanner.MEDIA_TYPES}


def read_cloud(path: PathLike) -> npt.NDArray[np.float32] | npt.NDArray[np.float64]:
    """The (N, 3) float32 points (float64 for the scanner files and a PLY of double coordinates) of a `.ply` (ASCII
    or binary), `.npy` ((N, 3), or (N, k > 3) whose first
    three columns are x, y, z) or `.xyz`/`.txt`/`.pts`/`.csv` file (one point per line, x y z first,
    separated by spaces or commas; lines starting with `#` are skipped), or of a scanner file: `.e57` (every
    scan, its pose applied, in the file's frame; points the file marks invalid left out), `.las`/`.laz` (scale
    and offset applied) or `.pcd` (points with a non-finite coordinate left out). Scanner files need
    `pip install "geoattn-client[scanner]"`; their points come in the order of the server's answers to
    `Client.predict_file`, row for row.

    Extra columns (normals, colours, intensities) are dropped: the cloud is what the server is asked about.
    A scanner file's points are float64: its coordinates are often far from zero (a UTM northing of 6.7
    million metres, where float32 steps by half a metre). `Client.predict` sends any cloud less an origin near
    its first point (`request.far_origin`), so both keep their millimetres.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".ply":
        return ply.points_of(ply.decode(path.read_bytes()))
    if suffix == ".npy":
        array = np.load(path, allow_pickle=False)
        if array.ndim != 2 or array.shape[1] < 3:
            raise ValueError(f"{path}: expected an (N, 3) array, found shape {array.shape}")
        return as_points(array[:, :3])
    if suffix in _XYZ:
        text = path.read_text().replace(",", " ")
        table = np.loadtxt(text.splitlines(), dtype=np.float64, comments="#", ndmin=2)
        if table.shape[1] < 3:
            raise ValueError(f"{path}: expected at least three columns (x y z), found {table.shape[1]}")
        return as_points(table[:, :3])
    if suffix in scanner.SUFFIXES:
        return scanner.read_points(path)
    raise ValueError(f"{path}: unknown cloud format {suffix!r} "
                     f"(expected .ply, .npy, {', '.join(_XYZ)}, {', '.join(scanner.SUFFIXES)})")


def media_type(path: PathLike, *, answer: bool = False) -> str:
    """The media type the server reads `path`'s format as (its `Content-Type`) or, with `answer`, writes it as
    (the `Accept` asking for it), by the file's extension."""
    table = ANSWERED_AS if answer else SENT_AS
    suffix = Path(path).suffix.lower()
    if suffix not in table:
        verb = "writes" if answer else "reads"
        raise ValueError(f"{path}: the server {verb} no {suffix or 'extensionless'} files "
                         f"(it {verb} {', '.join(table)})")
    return table[suffix]


def write_ply(path: PathLike, points: npt.ArrayLike, prediction: Prediction | None = None) -> None:
    """A binary PLY of `points` with the prediction's normals, sharp labels and probabilities and orientation
    confidence as vertex properties (`nx ny nz`, `sharp`, `sharp_probability`, `orient_confidence`): the same
    layout as the server's own PLY answers, which MeshLab, CloudCompare and Open3D read."""
    xyz = as_points(points)
    if prediction is not None and len(prediction) not in (0, len(xyz)):
        raise ValueError(f"the prediction has {len(prediction)} rows for {len(xyz)} points")
    data = ply.encode(
        xyz,
        normals=prediction.normals if prediction else None,
        sharp=prediction.sharp if prediction else None,
        sharp_probability=prediction.sharp_probability if prediction else None,
        orient_confidence=prediction.orient_confidence if prediction else None,
    )
    Path(path).write_bytes(data)
