"""Python client for geoattn: unit normals and sharp-feature labels for every point of a point cloud.

    from geoattn_client import Client, read_cloud
    client = Client("http://localhost:8080")
    prediction = client.predict(read_cloud("scan.ply"), model="ga")
"""

from importlib.metadata import PackageNotFoundError, version

from .client import Client
from .errors import (
    AuthenticationError,
    GeoattnError,
    InvalidInputError,
    NotReadyError,
    OverloadedError,
    RequestTimeoutError,
    RetryableError,
    ServerError,
    TooLargeError,
    TransportError,
    UnknownModelError,
    UnsupportedError,
)
from .files import read_cloud, write_ply
from .open3d_bridge import to_open3d
from .prediction import Prediction, ScanResult
from .progress import Progress
from .request import ScanFrame

try:
    __version__ = version("geoattn-client")
except PackageNotFoundError:  # imported from a source tree, not installed
    __version__ = "0+unknown"

__all__ = [
    "AuthenticationError", "Client", "GeoattnError", "InvalidInputError", "NotReadyError", "OverloadedError",
    "Prediction", "Progress", "RequestTimeoutError", "RetryableError", "ScanFrame", "ScanResult", "ServerError",
    "TooLargeError", "TransportError", "UnknownModelError", "UnsupportedError", "read_cloud", "to_open3d",
    "write_ply",
]
