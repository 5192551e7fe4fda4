"""geoattn-client's file helpers and Open3D bridge: clouds read from every format the server takes, PLY
written in the server's own layout (and read back by the server), Open3D handed the right arrays."""

import sys
import types

import numpy as np
import pytest

from geoattn_client import Client, Prediction, read_cloud, to_open3d, write_ply
from geoattn_client import ply

PTS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.5], [0.25, -2, 3]], dtype=np.float32)


def prediction(n=len(PTS)):
    rng = np.random.default_rng(0)
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    prob = rng.uniform(size=n).astype(np.float32)
    return Prediction(model="pca", normals=normals, sharp=prob >= 0.5, sharp_probability=prob,
                      orient_confidence=rng.uniform(size=n).astype(np.float32))


def test_write_ply_round_trips_points_and_predictions(tmp_path):
    p = prediction()
    write_ply(tmp_path / "out.ply", PTS, p)
    np.testing.assert_array_equal(read_cloud(tmp_path / "out.ply"), PTS)
    vertex = ply.decode((tmp_path / "out.ply").read_bytes())
    np.testing.assert_array_equal(np.stack([vertex["nx"], vertex["ny"], vertex["nz"]], 1), p.normals)
    np.testing.assert_array_equal(vertex["sharp"].astype(bool), p.sharp)
    np.testing.assert_array_equal(vertex["sharp_probability"], p.sharp_probability)
    np.testing.assert_array_equal(vertex["orient_confidence"], p.orient_confidence)
    write_ply(tmp_path / "bare.ply", PTS)
    assert set(ply.decode((tmp_path / "bare.ply").read_bytes())) == {"x", "y", "z"}
    with pytest.raises(ValueError):
        write_ply(tmp_path / "bad.ply", PTS[:3], p)


def test_read_cloud_formats(tmp_path):
    ascii_ply = ("ply\nformat ascii 1.0\ncomment by hand\nelement vertex 4\nproperty float x\nproperty float y\n"
                 "property float z\nproperty uchar red\nelement face 1\nproperty list uchar int vertex_indices\n"
                 "end_header\n" + "".join(f"{x} {y} {z} 7\n" for x, y, z in PTS) + "3 0 1 2\n")
    (tmp_path / "a.ply").write_text(ascii_ply)
    (tmp_path / "c.xyz").write_text("# x y z nx ny nz\n" + "".join(f"{x} {y} {z} 0 0 1\n" for x, y, z in PTS))
    (tmp_path / "d.csv").write_text("".join(f"{x},{y},{z}\n" for x, y, z in PTS))
    np.save(tmp_path / "e.npy", PTS.astype(np.float64))
    for name in ("a.ply", "c.xyz", "d.csv", "e.npy"):
        cloud = read_cloud(tmp_path / name)
        assert cloud.dtype == np.float32 and cloud.shape == (4, 3), name
        np.testing.assert_allclose(cloud, PTS, rtol=1e-6, err_msg=name)
    with pytest.raises(ValueError):
        read_cloud(tmp_path / "cloud.obj")


def test_binary_ply_with_faces_first_big_endian_and_doubles(tmp_path):
    head = ("ply\nformat binary_big_endian 1.0\nelement face 2\nproperty list uchar int vertex_indices\n"
            "element vertex 4\nproperty double x\nproperty int id\nproperty double y\nproperty double z\n"
            "end_header\n").encode()
    faces = b"".join(bytes([3]) + np.array(f, ">i4").tobytes() for f in ([0, 1, 2], [1, 2, 3]))
    rows = np.zeros(4, dtype=[("x", ">f8"), ("id", ">i4"), ("y", ">f8"), ("z", ">f8")])
    rows["x"], rows["y"], rows["z"], rows["id"] = PTS[:, 0], PTS[:, 1], PTS[:, 2], 5
    (tmp_path / "b.ply").write_bytes(head + faces + rows.tobytes())
    np.testing.assert_array_equal(read_cloud(tmp_path / "b.ply"), PTS)
    # Doubles stay doubles: coordinates far from zero keep their millimetres (float32 steps by 0.5 m at 6.7e6).
    rows["y"] = 6.7e6 + np.arange(4) * 1e-3
    (tmp_path / "far.ply").write_bytes(head + faces + rows.tobytes())
    far = read_cloud(tmp_path / "far.ply")
    assert far.dtype == np.float64 and np.array_equal(far[:, 1], rows["y"].astype(np.float64))
    (tmp_path / "cut.ply").write_bytes(head + faces + rows.tobytes()[:-5])
    with pytest.raises(ply.PlyError):
        read_cloud(tmp_path / "cut.ply")


def test_the_server_reads_what_write_ply_writes(server, tmp_path):
    """write_ply's files are PLY the server itself accepts (posted as application/x-ply)."""
    import urllib.request

    write_ply(tmp_path / "cloud.ply", PTS)
    body = (tmp_path / "cloud.ply").read_bytes()
    req = urllib.request.Request(f"http://{server.http}/v1/predict?model=pca&outputs=normals", data=body,
                                 headers={"Content-Type": "application/x-ply"})
    with urllib.request.urlopen(req, timeout=30) as r:
        import json

        assert json.load(r)["points"] == len(PTS)
    with Client(f"http://{server.http}") as c:
        assert c.predict(read_cloud(tmp_path / "cloud.ply"), model="pca").normals.shape == (4, 3)


def test_to_open3d(monkeypatch):
    """With a stand-in for Open3D when it is not installed (it is optional): the cloud gets the points,
    the normals, and grey-to-red colours by sharp probability."""
    try:
        import open3d  # noqa: F401
    except ImportError:
        monkeypatch.setitem(sys.modules, "open3d", None)
        with pytest.raises(ImportError, match="pip install open3d"):
            to_open3d(PTS)
        monkeypatch.setitem(sys.modules, "open3d", _fake_open3d())
    p = prediction()
    cloud = to_open3d(PTS, p)
    np.testing.assert_allclose(np.asarray(cloud.points), PTS)
    np.testing.assert_allclose(np.asarray(cloud.normals), p.normals, rtol=1e-6)
    colours = np.asarray(cloud.colors)
    assert colours.shape == (len(PTS), 3) and colours.min() >= 0 and colours.max() <= 1
    most, least = np.argmax(p.sharp_probability), np.argmin(p.sharp_probability)
    assert colours[most, 0] > colours[least, 0] and colours[most, 1] < colours[least, 1], "sharper is redder"


def _fake_open3d():
    o3d = types.ModuleType("open3d")

    class PointCloud:
        points = normals = colors = None

    o3d.geometry = types.SimpleNamespace(PointCloud=PointCloud)
    o3d.utility = types.SimpleNamespace(Vector3dVector=lambda a: np.array(a, dtype=np.float64))
    return o3d
