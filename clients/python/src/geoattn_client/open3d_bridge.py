"""Hand a prediction to Open3D for viewing and further processing. Open3D is large and optional
(`pip install geoattn-client[open3d]`), so it is imported only when asked for."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from .prediction import Prediction
from .request import PointsLike, as_points

GREY = np.array([0.7, 0.7, 0.7])
RED = np.array([0.9, 0.1, 0.1])


def sharp_colours(prediction: Prediction) -> npt.NDArray[np.float64] | None:
    """(N, 3) RGB in [0, 1]: grey to red with the sharp probability (labels alone: red or grey), so that
    feature lines stand out; None without sharp output."""
    if prediction.sharp_probability is not None:
        p = np.clip(prediction.sharp_probability.astype(np.float64), 0.0, 1.0)[:, None]
    elif prediction.sharp is not None:
        p = prediction.sharp.astype(np.float64)[:, None]
    else:
        return None
    colours: npt.NDArray[np.float64] = (1.0 - p) * GREY + p * RED
    return colours


def to_open3d(points: PointsLike, prediction: Prediction | None = None) -> Any:
    """An `open3d.geometry.PointCloud` of `points` with the prediction's normals and the sharp
    probability as colours (`open3d.visualization.draw_geometries([pcd], point_show_normal=True)`)."""
    try:
        import open3d as o3d
    except ImportError:
        raise ImportError("to_open3d needs Open3D: pip install open3d (or geoattn-client[open3d])") from None
    xyz = as_points(points)
    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(xyz.astype(np.float64))
    if prediction is not None:
        if prediction.normals is not None:
            cloud.normals = o3d.utility.Vector3dVector(prediction.normals.astype(np.float64))
        colours = sharp_colours(prediction)
        if colours is not None:
            cloud.colors = o3d.utility.Vector3dVector(colours)
    return cloud
