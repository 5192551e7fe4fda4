"""geoattn-client on scanner files (E57, LAS/LAZ, PCD) against the release binary: `Client.predict_file` sends
the file as it is and writes the server's answer file, every dimension of the input kept and the predictions
added; its `Prediction` pairs row for row with `read_cloud`'s points and equals a plain `predict` of them;
`orient="sensor"` turns each normal towards its own scan's sensor; over gRPC the file goes whole in one call.

pca only, on files of a few thousand points: fast. The readers' own libraries (pye57, laspy with lazrs,
pypcd4: `geoattn-client[scanner]`) check what was written; without them the tests skip, saying so.
"""

import sys

import numpy as np
import pytest

from geoattn_client import Client, InvalidInputError, ply, read_cloud

from conftest import REPO

# Beside the repository, as tests/scanner_files.rs finds them.
DATA = REPO.parent / "shared" / "data" / "scanner_files"
AUTZEN = DATA / "las" / "autzen.laz"
BUNNY = DATA / "e57" / "bunnyInt19.e57"
# One scan in spherical coordinates, half of its 360 records marked invalid.
SPHERICAL = DATA / "e57" / "tiny_spherical.e57"

pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason=f"no scanner test files at {DATA}")


@pytest.fixture(scope="module")
def client(server):
    with Client(f"http://{server.http}") as c:
        yield c


def test_laz_answer_keeps_every_dimension_and_adds_the_predictions(client, tmp_path):
    laspy = pytest.importorskip("laspy")
    out = tmp_path / "autzen.geoattn.laz"
    p = client.predict_file(AUTZEN, out, model="pca", orient="consistent")
    source, answer = laspy.read(str(AUTZEN)), laspy.read(str(out))
    assert p.model == "pca" and p.normals.shape == (len(source.points), 3) and p.sharp.shape == (len(source.points),)
    np.testing.assert_allclose(np.linalg.norm(p.normals, axis=1), 1, atol=1e-5)

    kept = list(source.point_format.dimension_names)
    added = ["NormalX", "NormalY", "NormalZ", "Sharp", "SharpProbability", "OrientConfidence"]
    assert list(answer.point_format.dimension_names) == kept + added
    for name in kept:
        np.testing.assert_array_equal(np.asarray(answer[name]), np.asarray(source[name]), err_msg=name)
    assert answer.header.scales.tolist() == source.header.scales.tolist()
    assert answer.header.offsets.tolist() == source.header.offsets.tolist()
    # The file's predictions are the Prediction's (pca is deterministic, so both requests agree).
    normals = np.stack([answer["NormalX"], answer["NormalY"], answer["NormalZ"]], axis=1)
    np.testing.assert_allclose(normals, p.normals, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(answer["Sharp"]).astype(bool), p.sharp)
    np.testing.assert_allclose(answer["OrientConfidence"], p.orient_confidence, atol=1e-6)


def test_e57_answer_keeps_invalid_records_and_the_prediction_skips_them(client, tmp_path):
    pye57 = pytest.importorskip("pye57")
    out = tmp_path / "spherical.geoattn.e57"
    p = client.predict_file(SPHERICAL, out, model="pca")
    points = read_cloud(SPHERICAL)
    assert len(points) == 180 and len(p) == 180, "the 180 invalid records are not predicted"

    e57 = pye57.E57(str(out))
    header = e57.get_header(0)
    fields = header.point_fields
    assert {"sphericalRange", "sphericalAzimuth", "sphericalElevation", "sphericalInvalidState"} <= set(fields)
    assert {"nor:normalX", "nor:normalY", "nor:normalZ", "geoattn:sharp", "geoattn:sharpProbability"} <= set(fields)
    assert header.point_count == 360, "every record kept"
    columns = _e57_columns(pye57, e57, header, ["nor:normalX", "nor:normalY", "nor:normalZ", "sphericalInvalidState"])
    valid = columns["sphericalInvalidState"] == 0
    normals = np.stack([columns["nor:normalX"], columns["nor:normalY"], columns["nor:normalZ"]], axis=1)
    np.testing.assert_allclose(normals[valid], p.normals, atol=1e-6)


def _e57_columns(pye57, e57, header, names):
    """Point fields pye57's own readers refuse (extensions such as `nor:normalX`), read through libE57."""
    n = header.point_count
    types = {"sphericalInvalidState": "i1", "cartesianInvalidState": "i1", "geoattn:sharp": "u1"}
    columns, buffers = {}, pye57.libe57.VectorSourceDestBuffer()
    for name in names:
        columns[name] = np.empty(n, types.get(name, "f4"))
        buffers.append(pye57.libe57.SourceDestBuffer(e57.image_file, name, columns[name], n, True, True))
    header.points.reader(buffers).read()
    return columns


@pytest.mark.parametrize("orient", ["none", "consistent"])
def test_predict_file_equals_predict_of_the_same_points(client, orient, tmp_path):
    """The server reads the file itself, and read_cloud reads the same points in the same order: the two
    predictions agree (exactly, for coordinates that float32 holds as they are)."""
    pytest.importorskip("pye57")
    pytest.importorskip("pypcd4")
    pcd = tmp_path / "sphere.pcd"
    _write_pcd(pcd, *_sphere_with_holes())
    for path in (BUNNY, pcd):
        from_file = client.predict_file(path, model="pca", orient=orient)
        plain = client.predict(read_cloud(path), model="pca", orient=orient)
        assert len(from_file) == len(plain), path.name
        np.testing.assert_allclose(from_file.normals, plain.normals, atol=1e-6, err_msg=path.name)
        np.testing.assert_allclose(from_file.sharp_probability, plain.sharp_probability, atol=1e-6, err_msg=path.name)
        if orient == "none":
            assert from_file.orient_confidence is None and plain.orient_confidence is None
        else:
            np.testing.assert_allclose(from_file.orient_confidence, plain.orient_confidence, atol=1e-6)


def test_coordinates_far_from_zero_keep_their_precision(client):
    """A lidar tile at a UTM northing of 6.7e6 m: read by the client in float64 and sent less an origin near its
    first point, it gets the normals the server gives the file it reads itself (float32 of the raw
    coordinates would step by half a metre there)."""
    pytest.importorskip("laspy")
    tile = DATA / "las" / "32-1-472-150-76.laz"
    points = read_cloud(tile)
    assert points.dtype == np.float64 and np.abs(points).max() > 6e6
    from_file = client.predict_file(tile, model="pca")
    plain = client.predict(points, model="pca")
    agree = np.abs(np.sum(from_file.normals * plain.normals, axis=1))
    assert np.mean(agree > 0.9999) > 0.999, np.sort(agree)[:5]


def _sphere_with_holes(n=600):
    """A unit sphere about (0, 0, 5) with an intensity column; two points without a return (NaN)."""
    rng = np.random.default_rng(7)
    xyz = rng.normal(size=(n, 3))
    xyz = xyz / np.linalg.norm(xyz, axis=1, keepdims=True) + [0, 0, 5]
    xyz[[3, 100]] = np.nan
    return xyz.astype(np.float32), rng.uniform(size=n).astype(np.float32)


def _write_pcd(path, xyz, intensity, viewpoint=(0.0, 0.0, 0.0)):
    """A binary PCD 0.7 written by hand (the sensor's position goes in VIEWPOINT), so the test does not
    depend on one library's writer."""
    rows = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    rows["x"], rows["y"], rows["z"], rows["intensity"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], intensity
    head = (f"VERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {len(xyz)}\n"
            f"HEIGHT 1\nVIEWPOINT {' '.join(map(str, viewpoint))} 1 0 0 0\nPOINTS {len(xyz)}\nDATA binary\n")
    path.write_bytes(head.encode() + rows.tobytes())


def test_pcd_oriented_towards_its_viewpoint(client, tmp_path):
    pypcd4 = pytest.importorskip("pypcd4")
    xyz, intensity = _sphere_with_holes()
    sensor = np.array([0.0, 4.0, 5.0])
    path, out = tmp_path / "sphere.pcd", tmp_path / "sphere.geoattn.pcd"
    _write_pcd(path, xyz, intensity, viewpoint=sensor)
    p = client.predict_file(path, out, model="pca", orient="sensor")
    finite = np.isfinite(xyz).all(axis=1)
    assert len(p) == finite.sum() == len(read_cloud(path))
    # Seen from outside the sphere, towards the sensor is outward on the near side, inward on the far one.
    towards = np.einsum("ij,ij->i", p.normals, sensor - xyz[finite])
    assert (towards > 0).mean() > 0.99

    answer = pypcd4.PointCloud.from_path(str(out))
    assert list(answer.fields) == ["x", "y", "z", "intensity", "normal_x", "normal_y", "normal_z", "sharp",
                                   "sharp_probability", "orient_confidence"]
    table = answer.numpy()
    assert len(table) == len(xyz), "every point kept, those without a return too"
    np.testing.assert_array_equal(table[:, 3], intensity)
    np.testing.assert_allclose(table[finite, 4:7], p.normals, atol=1e-6)


def test_multi_scan_e57_far_from_zero_orients_each_scan_towards_its_own_sensor(client, tmp_path):
    """Two scans, each of a sphere seen from its own pose half a million metres from the file's origin, some
    records invalid: the PLY answer has double x y z and a `scan` index, and each normal faces its own scan's
    sensor."""
    pye57 = pytest.importorskip("pye57")
    path = tmp_path / "two.e57"
    rng = np.random.default_rng(11)
    poses = [((500_000.0, 4_000_000.0, 10.0), (0.7071068, 0, 0, 0.7071068)),
             ((500_006.0, 4_000_000.0, 10.0), (1, 0, 0, 0))]
    writer = pye57.E57(str(path), mode="w")
    for k, (translation, rotation) in enumerate(poses):
        local = rng.normal(size=(700, 3))
        local = 2 * local / np.linalg.norm(local, axis=1, keepdims=True) + [5.0 if k == 0 else -3.0, 0, 0]
        invalid = np.zeros(len(local), np.int8)
        invalid[:20] = 2
        writer.write_scan_raw({"cartesianX": local[:, 0], "cartesianY": local[:, 1], "cartesianZ": local[:, 2],
                               "cartesianInvalidState": invalid},
                              rotation=np.array(rotation, dtype=float), translation=np.array(translation))
    writer.close()

    out = tmp_path / "two.geoattn.ply"
    p = client.predict_file(path, out, model="pca", orient="sensor")
    assert len(p) == 2 * 680 == len(read_cloud(path))
    vertex = ply.decode(out.read_bytes())
    assert vertex["x"].dtype == np.float64, "coordinates far from zero come as double"
    np.testing.assert_array_equal(vertex["scan"], np.repeat([0, 1], 680))
    xyz = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1)
    sensors = np.array([t for t, _ in poses])[vertex["scan"]]
    assert (np.einsum("ij,ij->i", p.normals, sensors - xyz) > 0).all()
    # read_cloud applies the poses as the server does (to float32's precision at half a million).
    np.testing.assert_allclose(read_cloud(path), xyz, atol=0.5)


def test_orient_sensor_needs_a_file_with_sensors(client):
    with pytest.raises(InvalidInputError) as e:
        client.predict_file(AUTZEN, model="pca", orient="sensor")
    assert e.value.kind == "invalid_parameter" and "sensor" in e.value.message
    with pytest.raises(InvalidInputError):
        client.predict(np.random.default_rng(0).normal(size=(50, 3)), model="pca", orient="sensor")


def test_file_only_is_one_request_and_needs_no_reader(client, tmp_path, monkeypatch):
    """prediction=False writes the answer and returns None; sending a file needs none of the optional readers."""
    for module in ("pye57", "laspy", "lazrs", "pypcd4"):
        monkeypatch.setitem(sys.modules, module, None)
    out = tmp_path / "bunny.geoattn.e57"
    assert client.predict_file(BUNNY, out, model="pca", outputs="normals", prediction=False) is None
    assert out.read_bytes()[:8] == b"ASTM-E57"
    p = client.predict_file(AUTZEN, tmp_path / "autzen.ply", model="pca", outputs=["sharp"])
    assert p.normals is None and p.sharp is not None
    assert ply.decode((tmp_path / "autzen.ply").read_bytes())["x"].dtype == np.float64
    with pytest.raises(ImportError, match=r"geoattn-client\[scanner\]"):
        read_cloud(BUNNY)
    with pytest.raises(ImportError, match=r"geoattn-client\[scanner\]"):
        read_cloud(AUTZEN)
    with pytest.raises(ValueError, match="writes no .xyz"):
        client.predict_file(AUTZEN, tmp_path / "autzen.xyz", model="pca")
    with pytest.raises(ValueError, match="reads no .obj"):
        client.predict_file(tmp_path / "cloud.obj", model="pca")


def test_grpc_sends_a_file_whole_in_one_call(server, client, tmp_path):
    laspy = pytest.importorskip("laspy")
    over_http = client.predict_file(AUTZEN, model="pca", orient="consistent")
    out = tmp_path / "autzen.grpc.laz"
    with Client(f"grpc://{server.grpc}") as c:
        p = c.predict_file(AUTZEN, out, model="pca", orient="consistent")
        np.testing.assert_allclose(p.normals, over_http.normals, atol=1e-6)
        np.testing.assert_allclose(p.orient_confidence, over_http.orient_confidence, atol=1e-6)
        answer = laspy.read(str(out))
        np.testing.assert_allclose(np.stack([answer["NormalX"], answer["NormalY"], answer["NormalZ"]], 1), p.normals,
                                   atol=1e-6)
        with pytest.raises(InvalidInputError, match="sensor"):
            c.predict_file(AUTZEN, model="pca", orient="sensor")
        with pytest.raises(InvalidInputError, match="sensor"):
            c.predict(np.zeros((10, 3)), model="pca", orient="sensor")
        with pytest.raises(InvalidInputError, match="sensor"):
            c.stream_scan([np.zeros((10, 3))], model="pca", orient="sensor")