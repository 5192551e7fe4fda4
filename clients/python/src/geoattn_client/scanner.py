"""Scanner files (E57, LAS/LAZ, PCD): their points read on the client, and the media types the server reads
and writes them as.

Reading them needs libraries the client does not otherwise depend on, imported only when such a file is read:
`pip install "geoattn-client[scanner]"` (pye57, laspy with the lazrs LASzip backend, pypcd4). Sending one
whole (`Client.predict_file`) needs none of them: the server reads the file itself.

The points come out as the server reads them for its PLY and JSON answers, so that a prediction's rows and
these points pair up: an E57's scans one after the other in the file's frame (each scan's pose applied,
spherical coordinates turned Cartesian, points the file marks invalid left out), a LAS file's points with
its scale and offset applied, a PCD's points as stored less those with a non-finite coordinate.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path
from types import ModuleType

import numpy as np
import numpy.typing as npt

PathLike = str | os.PathLike[str]

# What the server's `Content-Type` / `Accept` call each file, by extension.
MEDIA_TYPES = {
    ".e57": "model/e57",
    ".las": "application/vnd.las",
    ".laz": "application/vnd.laszip",
    ".pcd": "application/x-pcd",
}
SUFFIXES = tuple(MEDIA_TYPES)

_EXTRA = 'pip install "geoattn-client[scanner]"'


def _require(module: str, what: str) -> ModuleType:
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"reading {what} files needs {module}: {_EXTRA} ({e})") from None


def read_points(path: PathLike) -> npt.NDArray[np.float64]:
    """The (N, 3) float64 points of a `.e57`, `.las`, `.laz` or `.pcd` file."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".e57":
        return _read_e57(path)
    if suffix in (".las", ".laz"):
        return _read_las(path)
    if suffix == ".pcd":
        return _read_pcd(path)
    raise ValueError(f"{path}: not a scanner file ({', '.join(SUFFIXES)})")


def _read_e57(path: Path) -> npt.NDArray[np.float64]:
    pye57 = _require("pye57", "E57")
    e57 = pye57.E57(str(path))
    try:
        scans = []
        for index in range(e57.scan_count):
            if e57.get_header(index).point_count == 0:
                continue
            # transform=True (the default) applies the pose and turns spherical coordinates Cartesian; points
            # with a non-zero invalid state are dropped, as the server drops them.
            data = e57.read_scan(index, ignore_missing_fields=True)
            scans.append(np.stack([data["cartesianX"], data["cartesianY"], data["cartesianZ"]], axis=1))
    finally:
        e57.close()
    return np.concatenate(scans).astype(np.float64) if scans else np.zeros((0, 3))


def _read_las(path: Path) -> npt.NDArray[np.float64]:
    laspy = _require("laspy", "LAS/LAZ")
    if path.suffix.lower() == ".laz" and not laspy.LazBackend.detect_available():
        raise ImportError(f"reading LAZ files needs a LASzip backend for laspy (lazrs): {_EXTRA}")
    las = laspy.read(str(path))
    # x, y, z are the stored integers with the header's scale and offset applied, in float64.
    return np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1).astype(np.float64)


def _read_pcd(path: Path) -> npt.NDArray[np.float64]:
    _require("pypcd4", "PCD")
    from pypcd4 import PointCloud

    cloud = PointCloud.from_path(str(path))
    missing = [axis for axis in ("x", "y", "z") if axis not in cloud.fields]
    if missing:
        raise ValueError(f"{path}: the PCD file has no {', '.join(missing)} field")
    xyz = np.asarray(cloud.numpy(("x", "y", "z")), dtype=np.float64).reshape(-1, 3)
    # PCL marks points it has no return for with NaN coordinates; the server skips them.
    return xyz[np.isfinite(xyz).all(axis=1)]
