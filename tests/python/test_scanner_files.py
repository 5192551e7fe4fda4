"""Scanner files (E57, LAS/LAZ, PCD) through `geoattn predict` and `POST /v1/predict`, read back by the field's own
readers: pye57 (libE57Format), laspy + lazrs (LASzip) and pypcd4. What went in comes out as it was, with the
predictions added; the normals are unit vectors and, with orient=sensor, face the sensor of each point's own scan.

The real files are the shared set (../shared/data/scanner_files, or $GEOATTN_SCANNER_FILES)."""

import json
import os
import struct
import subprocess
import types
import urllib.error
import urllib.request
import uuid
from pathlib import Path

import laspy
import numpy as np
import pye57
import pypcd4
import pytest
from laspy.vlrs.vlrlist import VLRList
from pye57 import libe57

from conftest import BINARY, REPO

SCANNER_FILES = Path(os.environ.get("GEOATTN_SCANNER_FILES", REPO.parent / "shared" / "data" / "scanner_files"))
NOR_URL = "http://www.libe57.org/E57_NOR_surface_normals.txt"
NORMALS = ["nor:normalX", "nor:normalY", "nor:normalZ"]
# Every file of the shared e57/ folder that is a valid E57 (read_error.e57 is libE57Format's reproduction of an
# old reader bug: a valid file that libE57Format, pye57 and geoattn all read).
GOOD_E57 = ["bunnyDouble", "bunnyFloat", "bunnyInt19", "tinyCartesianFloatRgb", "tiny_spherical",
            "tiny_pc_and_images", "integer_intensity", "read_error"]
REAL_LAS = ["autzen.las", "autzen.laz", "extrabytes.laz", "32-1-472-150-76.laz"]
MIME = {".e57": "model/e57", ".las": "application/vnd.las", ".laz": "application/vnd.laszip",
        ".pcd": "application/x-pcd"}


def shared(path):
    at = SCANNER_FILES / path
    assert at.exists(), f"{at} missing (the scanner files live in ../shared/data/scanner_files)"
    return at


# ---------------------------------------------------------------------------------------------------------------
# Running the binary and the server


def predict(src, dst, *args, check=True):
    """`geoattn predict src -o dst args`, with the repository's models."""
    run = subprocess.run([str(BINARY), "predict", str(src), "-o", str(dst), "--models-dir", str(REPO / "models"),
                          *map(str, args)], capture_output=True, text=True, timeout=300)
    if check:
        assert run.returncode == 0, f"geoattn predict {src} {args} exited {run.returncode}: {run.stderr[-2000:]}"
    return run


def post(server, body, content_type, query="model=pca&orient=consistent", accept=None):
    """POST /v1/predict: (status, Content-Type, body)."""
    headers = {"Content-Type": content_type}
    if accept:
        headers["Accept"] = accept
    req = urllib.request.Request(f"http://{server.http}/v1/predict?{query}", data=body, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=120) as r:
            return r.status, r.headers.get("Content-Type"), r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers.get("Content-Type"), e.read()


def assert_unit(normals, what):
    normals = np.asarray(normals, np.float64)
    assert np.all(np.isfinite(normals)), f"{what}: non-finite normals"
    err = np.abs(np.linalg.norm(normals, axis=1) - 1)
    assert err.max() < 1e-4, f"{what}: normals not unit length (worst |n| - 1 = {err.max():.2e})"


def share_facing(normals, points, sensor):
    """Share of points whose normal n has n . (sensor - p) > 0."""
    return float(np.mean(np.sum(np.asarray(normals, np.float64) * (np.asarray(sensor, np.float64) - points), 1) > 0))


# ---------------------------------------------------------------------------------------------------------------
# E57: the node tree as libE57Format reads it, and point fields by name


def tree(node):
    """The E57 node tree under `node` as plain values: dicts, lists and tagged tuples (blobs read whole)."""
    if isinstance(node, libe57.StructureNode):
        return {node.get(i).elementName(): tree(node.get(i)) for i in range(node.childCount())}
    t = node.type()
    nt = libe57.NodeType
    if t == nt.E57_STRUCTURE:
        return tree(libe57.StructureNode(node))
    if t == nt.E57_VECTOR:
        v = libe57.VectorNode(node)
        return [tree(v.get(i)) for i in range(v.childCount())]
    if t == nt.E57_STRING:
        return ("string", libe57.StringNode(node).value())
    if t == nt.E57_FLOAT:
        f = libe57.FloatNode(node)
        return ("float", f.precision() == libe57.FloatPrecision.E57_SINGLE, f.value(), f.minimum(), f.maximum())
    if t == nt.E57_INTEGER:
        f = libe57.IntegerNode(node)
        return ("integer", f.value(), f.minimum(), f.maximum())
    if t == nt.E57_SCALED_INTEGER:
        f = libe57.ScaledIntegerNode(node)
        return ("scaled", f.rawValue(), f.minimum(), f.maximum(), f.scale(), f.offset())
    if t == nt.E57_BLOB:
        b = libe57.BlobNode(node)
        buf = np.zeros(b.byteCount(), np.uint8)
        if len(buf):
            b.read(buf, 0, len(buf))
        return ("blob", buf.tobytes())
    if t == nt.E57_COMPRESSED_VECTOR:
        c = libe57.CompressedVectorNode(node)
        return ("points", c.childCount(), tree(c.prototype()))
    raise AssertionError(f"node type {t}")


STATE_MAX = {"cartesianInvalidState": 2, "sphericalInvalidState": 2, "isColorInvalid": 1, "isIntensityInvalid": 1,
             "isTimeStampInvalid": 1}
DERIVED = {"cartesianBounds", "sphericalBounds", "indexBounds"}


def same_field(name, a, b):
    """A prototype field kept: same type and limits (the prototype's own value means nothing); single-precision
    limits compared as float32, flags' limits widened to the standard's range allowed."""
    if a[0] != b[0]:
        return False
    if a[0] == "float":
        if a[1] != b[1]:
            return False
        cast = np.float32 if a[1] else np.float64
        return cast(a[3]) == cast(b[3]) and cast(a[4]) == cast(b[4])
    if a[0] == "integer":
        if name in STATE_MAX:
            return b[2] == 0 and a[2] >= 0 and a[3] <= b[3] <= STATE_MAX[name]
        return a[2:] == b[2:]
    return a[2:] == b[2:]


def e57_losses(a, b, path=""):
    """Where tree `b` (the output) does not keep tree `a` (the input). The library version is the writer's; the
    prototype may gain the predictions' fields and a scan the bounds a writer derives."""
    out = []
    if isinstance(a, dict) and isinstance(b, dict):
        for k in a:
            if k not in b:
                out.append(f"lost {path}/{k}")
            elif path == "" and k == "e57LibraryVersion":
                continue
            elif path.endswith("/prototype"):
                if not same_field(k, a[k], b[k]):
                    out.append(f"changed {path}/{k}: {a[k]} -> {b[k]}")
            else:
                out += e57_losses(a[k], b[k], f"{path}/{k}")
        for k in b:
            if k in a:
                continue
            ours = path.endswith("/prototype") and k.split(":")[0] in ("nor", "geoattn")
            derived = path.startswith("/data3D/") and path.count("/") == 2 and k in DERIVED
            if not (ours or derived):
                out.append(f"added {path}/{k}")
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{path}: {len(a)} children -> {len(b)}")
        for i, (x, y) in enumerate(zip(a, b)):
            out += e57_losses(x, y, f"{path}/{i}")
    elif isinstance(a, tuple) and a[:1] == ("points",) and isinstance(b, tuple) and b[:1] == ("points",):
        if a[1] != b[1]:
            out.append(f"{path}: {a[1]} points -> {b[1]}")
        out += e57_losses(a[2], b[2], path + "/prototype")
    elif a != b:
        out.append(f"changed {path}: {str(a)[:120]} -> {str(b)[:120]}")
    return out


def e57_fields(e, scan, names=None):
    """Point fields of scan `scan` by name, as stored: floats as float64, integers as int64, scaled integers raw."""
    header = e.get_header(scan)
    n = header.point_count
    proto = tree(header.points.prototype())
    names = list(proto) if names is None else names
    out, bufs = {}, libe57.VectorSourceDestBuffer()
    for name in names:
        kind = proto[name][0]
        # 'q', not numpy's int64 default 'l', which the bindings take for a 32-bit long
        out[name] = np.zeros(n, "d" if kind == "float" else "q")
        bufs.append(libe57.SourceDestBuffer(e.image_file, name, out[name], n, True, False))
    if n:
        reader = header.points.reader(bufs)
        reader.read()
        reader.close()
    return out


def e57_normals(e, scan):
    f = e57_fields(e, scan, NORMALS)
    return np.stack([f[k] for k in NORMALS], 1)


def local_points(fields):
    """A scan's points in its own frame, from cartesian or spherical coordinates (values, not raw integers)."""
    if "cartesianX" in fields:
        return np.stack([fields[k] for k in ("cartesianX", "cartesianY", "cartesianZ")], 1).astype(np.float64)
    r, az, el = (fields[k].astype(np.float64) for k in ("sphericalRange", "sphericalAzimuth", "sphericalElevation"))
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)


def e57_values(e, scan):
    """Every field of a scan with scaling applied (for the geometry)."""
    header = e.get_header(scan)
    n = header.point_count
    out, bufs = {}, libe57.VectorSourceDestBuffer()
    for name in header.point_fields:
        out[name] = np.zeros(n, np.float64)
        bufs.append(libe57.SourceDestBuffer(e.image_file, name, out[name], n, True, True))
    reader = header.points.reader(bufs)
    reader.read()
    reader.close()
    return out


def invalid_mask(fields):
    state = fields.get("cartesianInvalidState", fields.get("sphericalInvalidState"))
    return np.zeros(len(next(iter(fields.values()))), bool) if state is None else state != 0


def extensions(e):
    f = e.image_file
    return {f.extensionsPrefix(i): f.extensionsUri(i) for i in range(f.extensionsCount())}


# ---------------------------------------------------------------------------------------------------------------
# E57 written by pye57: three scans, each seen from its own sensor, with poses far from the identity

GPS_2024 = 1.4e9  # a GPS time, seconds


class DatedE57(pye57.E57):
    """pye57's writer with a real creation date and a CRS (pye57 writes a zero date otherwise)."""

    def write_default_header(self):
        imf, root = self.image_file, self.root
        imf.extensionsAdd("", libe57.E57_V1_0_URI)
        root.set("formatName", libe57.StringNode(imf, "ASTM E57 3D Imaging Data File"))
        root.set("guid", libe57.StringNode(imf, "{%s}" % uuid.uuid4()))
        root.set("versionMajor", libe57.IntegerNode(imf, libe57.E57_FORMAT_MAJOR))
        root.set("versionMinor", libe57.IntegerNode(imf, libe57.E57_FORMAT_MINOR))
        root.set("e57LibraryVersion", libe57.StringNode(imf, libe57.E57_LIBRARY_ID))
        root.set("coordinateMetadata", libe57.StringNode(imf, "EPSG:32610"))
        created = libe57.StructureNode(imf)
        created.set("dateTimeValue", libe57.FloatNode(imf, GPS_2024 + 1234.5))
        created.set("isAtomicClockReferenced", libe57.IntegerNode(imf, 1))
        root.set("creationDateTime", created)
        root.set("data3D", libe57.VectorNode(imf, True))
        root.set("images2D", libe57.VectorNode(imf, True))


def quaternion(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.array([np.cos(angle / 2), *(np.sin(angle / 2) * axis)])


def sphere_cap(rng, n, center, radius):
    """Points of a sphere's side that faces the origin (the sensor): their normals are along the line of sight."""
    c = np.asarray(center, float)
    toward = -c / np.linalg.norm(c)
    u = rng.normal(size=(n * 5, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u = u[u @ toward > 0.5][:n]
    assert len(u) == n
    return c + radius * u


def box_faces(rng, n, center, half):
    """Points on the faces of an axis-aligned box that the origin sees."""
    c, half = np.asarray(center, float), np.asarray(half, float)
    faces = [(k, s) for k in range(3) for s in (-1, 1) if -s * (c[k] + s * half[k]) > 0.2]
    pts = []
    for k, s in faces:
        p = c + rng.uniform(-1, 1, size=(n // len(faces), 3)) * half
        p[:, k] = c[k] + s * half[k]
        pts.append(p)
    return np.concatenate(pts)


def scan_fields(rng, pts):
    n = len(pts)
    return {"cartesianX": pts[:, 0].astype(np.float32), "cartesianY": pts[:, 1].astype(np.float32),
            "cartesianZ": pts[:, 2].astype(np.float32), "intensity": rng.uniform(0, 1, n).astype(np.float32),
            "colorRed": rng.integers(0, 256, n).astype(np.uint8),
            "colorGreen": rng.integers(0, 256, n).astype(np.uint8),
            "colorBlue": rng.integers(0, 256, n).astype(np.uint8)}


def scan_header(name, pts, rotation, translation, k):
    """What pye57's write_scan_raw takes from a scan header: pose, conditions, acquisition times, bounds."""
    lo, hi = pts.min(0), pts.max(0)
    return types.SimpleNamespace(
        name=name, rotation=rotation, translation=translation, temperature=21.5 + k, relativeHumidity=40.0 + k,
        atmosphericPressure=101325.0 - 10 * k, acquisitionStart_dateTimeValue=GPS_2024 + 600 * k,
        acquisitionStart_isAtomicClockReferenced=1, acquisitionEnd_dateTimeValue=GPS_2024 + 600 * k + 42.25,
        acquisitionEnd_isAtomicClockReferenced=0, intensityMinimum=0.0, intensityMaximum=1.0,
        xMinimum=lo[0], yMinimum=lo[1], zMinimum=lo[2], xMaximum=hi[0], yMaximum=hi[1], zMaximum=hi[2])


def three_scans(path, per_scan=1500):
    """A sphere cap, a box and a sphere cap, each 4-6 m in front of its own sensor, the last scan ~1.4 km away."""
    rng = np.random.default_rng(7)
    scans = [
        ("sphere", sphere_cap(rng, per_scan, (0.3, -0.2, 5.0), 1.0), quaternion([0, 0, 1], 0.7), [12.5, -30.25, 1.5]),
        ("box", box_faces(rng, per_scan, (3.0, 2.0, 4.0), (1.0, 0.8, 1.2)), quaternion([1, 2, 0.5], 2.1),
         [-45.0, 20.0, 3.0]),
        ("far", sphere_cap(rng, per_scan, (-4.0, 1.0, 0.5), 1.5), quaternion([0.3, -1, 1], -1.3),
         [1012.0, 987.5, -4.25]),
    ]
    e = DatedE57(str(path), mode="w")
    for k, (name, pts, rotation, translation) in enumerate(scans):
        e.write_scan_raw(scan_fields(rng, pts), scan_header=scan_header(name, pts, rotation, np.array(translation), k))
    e.close()


@pytest.fixture(scope="module")
def three_scan_e57(tmp_path_factory):
    path = tmp_path_factory.mktemp("e57") / "three_scans.e57"
    three_scans(path)
    return path


def check_three_scans(src, dst):
    """dst is src with normals facing each scan's own sensor, in the scan's frame, and nothing else changed."""
    a, b = pye57.E57(str(src)), pye57.E57(str(dst))
    assert b.scan_count == a.scan_count == 3
    assert extensions(b).get("nor") == NOR_URL
    for i in range(3):
        ha, hb = a.get_header(i), b.get_header(i)
        assert hb.point_count == ha.point_count
        assert hb["guid"].value() == ha["guid"].value() and hb["name"].value() == ha["name"].value()
        np.testing.assert_array_equal(hb.rotation, ha.rotation)
        np.testing.assert_array_equal(hb.translation, ha.translation)
        raw_a, raw_b = a.read_scan_raw(i), b.read_scan_raw(i, ignore_unsupported_fields=True)
        assert set(raw_a) == {"cartesianX", "cartesianY", "cartesianZ", "intensity", "colorRed", "colorGreen",
                              "colorBlue"}
        for name, values in raw_a.items():
            np.testing.assert_array_equal(raw_b[name], values, err_msg=f"scan {i} {name}")
        assert {*NORMALS, "geoattn:sharp", "geoattn:sharpProbability", "geoattn:orientConfidence"} <= set(
            hb.point_fields)
        normals = e57_normals(b, i)
        assert_unit(normals, f"scan {i}")
        local = np.stack([raw_a[k] for k in ("cartesianX", "cartesianY", "cartesianZ")], 1).astype(np.float64)
        facing = share_facing(normals, local, [0, 0, 0])
        assert facing >= 0.99, f"scan {i} ({hb['name'].value()}): {facing:.1%} of normals face its sensor"
        ours = e57_fields(b, i, ["geoattn:sharp", "geoattn:sharpProbability", "geoattn:orientConfidence"])
        assert set(np.unique(ours["geoattn:sharp"])) <= {0, 1}
        for k in ("geoattn:sharpProbability", "geoattn:orientConfidence"):
            assert np.all((ours[k] >= 0) & (ours[k] <= 1)), k
    losses = e57_losses(tree(a.root), tree(b.root))
    assert not losses, "\n".join(losses)


def test_three_scan_e57_sensor_orientation_with_ga(three_scan_e57, tmp_path):
    """Each scan's normals face its own sensor (its pose's translation), written in the scan's own frame; poses,
    GUIDs, names, times, bounds and every stored value as they were."""
    out = tmp_path / "out.e57"
    predict(three_scan_e57, out, "--model", "ga", "--orient", "sensor")
    check_three_scans(three_scan_e57, out)


def test_three_scan_e57_over_http(server, three_scan_e57, tmp_path):
    body = three_scan_e57.read_bytes()
    status, ctype, answer = post(server, body, "model/e57", "model=pca&orient=sensor")
    assert status == 200, answer[:500]
    assert ctype == "model/e57"
    (tmp_path / "answer.e57").write_bytes(answer)
    check_three_scans(three_scan_e57, tmp_path / "answer.e57")
    status, ctype, answer = post(server, body, "model/e57", "model=pca&orient=sensor", accept="application/json")
    assert status == 200 and ctype.startswith("application/json")
    reply = json.loads(answer)
    assert reply["points"] == 4500 and len(reply["normals"]) == 4500


def test_e57_dates_as_libe57_writes_them_are_kept(tmp_path):
    """pye57 (libE57Format) writes a zero date as an empty element (`<dateTimeValue type="Float"/>`): the file's
    creationDateTime and each scan's acquisitionStart/End are still there after geoattn writes it."""
    rng = np.random.default_rng(2)
    src, dst = tmp_path / "plain.e57", tmp_path / "out.e57"
    e = pye57.E57(str(src), mode="w")
    e.write_scan_raw(scan_fields(rng, sphere_cap(rng, 400, (0, 0, 4), 1.0)), name="plain")
    e.close()
    predict(src, dst, "--model", "pca")
    a, b = pye57.E57(str(src)), pye57.E57(str(dst))
    losses = e57_losses(tree(a.root), tree(b.root))
    assert not losses, "\n".join(losses)


# ---------------------------------------------------------------------------------------------------------------
# The shared E57 files


@pytest.mark.parametrize("name", GOOD_E57)
def test_real_e57_round_trips(name, tmp_path):
    """Every point field as stored (raw), the point counts, and normals: unit where the point has coordinates,
    zero (and sharp 0) where the file marks them invalid."""
    src, dst = shared(f"e57/{name}.e57"), tmp_path / "out.e57"
    predict(src, dst, "--model", "pca")
    a, b = pye57.E57(str(src)), pye57.E57(str(dst))
    assert b.scan_count == a.scan_count
    assert extensions(b).get("nor") == NOR_URL
    for i in range(a.scan_count):
        ha, hb = a.get_header(i), b.get_header(i)
        assert hb.point_count == ha.point_count
        assert hb.point_fields[:len(ha.point_fields)] == ha.point_fields
        fa, fb = e57_fields(a, i), e57_fields(b, i)
        for field, values in fa.items():
            np.testing.assert_array_equal(fb[field], values, err_msg=f"{name} scan {i} {field}")
        raw_a, raw_b = a.read_scan_raw(i, ignore_unsupported_fields=True), b.read_scan_raw(
            i, ignore_unsupported_fields=True)
        for field, values in raw_a.items():
            np.testing.assert_array_equal(raw_b[field], values, err_msg=f"{name} scan {i} {field} (pye57)")
        normals = e57_normals(b, i)
        invalid = invalid_mask(fa)
        assert_unit(normals[~invalid], f"{name} scan {i}")
        assert np.all(normals[invalid] == 0), f"{name}: invalid points with a non-zero normal"
        sharp = e57_fields(b, i, ["geoattn:sharp", "geoattn:sharpProbability"])
        assert np.all(sharp["geoattn:sharp"][invalid] == 0) and np.all(sharp["geoattn:sharpProbability"][invalid] == 0)
        if name == "tiny_spherical":
            assert invalid.sum() == 180 and (~invalid).sum() == 180


@pytest.mark.parametrize("name", GOOD_E57)
def test_real_e57_keeps_its_metadata_and_images(name, tmp_path):
    """The whole E57 tree as libE57Format reads it (root, scans, images with their blobs) is kept."""
    src, dst = shared(f"e57/{name}.e57"), tmp_path / "out.e57"
    predict(src, dst, "--model", "pca")
    a, b = pye57.E57(str(src)), pye57.E57(str(dst))
    if name == "tiny_pc_and_images":
        assert b.root["images2D"].childCount() == a.root["images2D"].childCount() == 4
    losses = e57_losses(tree(a.root), tree(b.root))
    assert not losses, "\n".join(losses)


def test_real_spherical_scan_faces_its_sensor(tmp_path):
    """A spherical scan seen from its sensor at the scan origin: orient=sensor turns the normals towards it.
    (read_error.e57, the other spherical one, has every point at the origin.)"""
    src, dst = shared("e57/tiny_spherical.e57"), tmp_path / "out.e57"
    predict(src, dst, "--model", "pca", "--orient", "sensor")
    b = pye57.E57(str(dst))
    values = e57_values(b, 0)
    valid = ~invalid_mask(values)
    normals = e57_normals(b, 0)[valid]
    facing = share_facing(normals, local_points(values)[valid], [0, 0, 0])
    assert facing >= 0.99, f"{facing:.1%} of normals face the sensor"


def test_real_e57_images_over_http(server):
    src = shared("e57/tiny_pc_and_images.e57").read_bytes()
    status, ctype, answer = post(server, src, "model/e57", "model=pca")
    assert status == 200 and ctype == "model/e57", answer[:300]
    status, ctype, ply = post(server, src, "model/e57", "model=pca", accept="application/x-ply")
    assert status == 200 and ctype == "application/x-ply" and ply.startswith(b"ply\n")
    assert b"element vertex 2\n" in ply


# ---------------------------------------------------------------------------------------------------------------
# LAS / LAZ


def las_layout(data):
    """The raw parts of a LAS file: its public header block, VLRs and EVLRs as (user_id, record_id, description,
    payload)."""
    assert data[:4] == b"LASF"
    minor = data[25]
    header_size, offset, n_vlrs = struct.unpack_from("<HIi", data, 94)

    def strip(b):
        return b.split(b"\0", 1)[0].decode("ascii", "replace")

    vlrs, at = [], header_size
    for _ in range(n_vlrs):
        user, record, length, desc = struct.unpack_from("<16sHH32s", data, at + 2)
        vlrs.append((strip(user), record, strip(desc), data[at + 54:at + 54 + length]))
        at += 54 + length
    evlrs = []
    if minor >= 4:
        start, count = struct.unpack_from("<QI", data, 235)
        at = start
        for _ in range(count):
            user, record, length, desc = struct.unpack_from("<16sHQ32s", data, at + 2)
            evlrs.append((strip(user), record, strip(desc), data[at + 60:at + 60 + length]))
            at += 60 + length
    return data[:header_size], vlrs, evlrs


# The header fields that change when records grow: offset to the points, VLR count, record length, EVLR start.
_LAS_MOVING = [(96, 104), (105, 107), (235, 243)]


def las_header_kept(a, b):
    """The public header blocks equal except where the new records and VLR move things."""
    if len(a) != len(b):
        return [f"header size {len(a)} -> {len(b)}"]
    a, b = bytearray(a), bytearray(b)
    for lo, hi in _LAS_MOVING:
        if hi <= len(a):
            a[lo:hi] = b[lo:hi] = bytes(hi - lo)
    a[104] &= 0x3F  # the compression bits of the point format
    b[104] &= 0x3F
    names = [(0, "signature"), (4, "file source id"), (6, "global encoding"), (8, "GUID"), (24, "version"),
             (26, "system id"), (58, "software"), (90, "creation date"), (94, "header size"), (104, "point format"),
             (107, "point counts"), (131, "scales"), (155, "offsets"), (179, "bounds"), (227, "1.3+ fields"),
             (len(a), "")]
    return [f"{names[i][1]}: {bytes(a[lo:names[i + 1][0]]).hex()} -> {bytes(b[lo:names[i + 1][0]]).hex()}"
            for i, (lo, _) in enumerate(names[:-1]) if a[lo:names[i + 1][0]] != b[lo:names[i + 1][0]]]


def extra_bytes_names(payload):
    """(name, data type) of each extra-bytes descriptor."""
    return [(payload[i + 4:i + 36].split(b"\0", 1)[0].decode(), payload[i + 2]) for i in range(0, len(payload), 192)]


ADDED = [("NormalX", 9), ("NormalY", 9), ("NormalZ", 9), ("Sharp", 1), ("SharpProbability", 9)]


def check_las(src, dst, oriented):
    """dst is src with every header field, VLR, EVLR, point record (byte for byte) and dimension kept, and
    NormalX/Y/Z, Sharp, SharpProbability (and OrientConfidence when oriented) added as described extra bytes."""
    a_bytes, b_bytes = Path(src).read_bytes(), Path(dst).read_bytes()
    ha, vlrs_a, evlrs_a = las_layout(a_bytes)
    hb, vlrs_b, evlrs_b = las_layout(b_bytes)
    changed = las_header_kept(ha, hb)
    assert not changed, f"{Path(src).name}: header not kept: {changed}"
    assert evlrs_b == evlrs_a

    def other(vlrs):
        return [v for v in vlrs if (v[0], v[1]) not in {("LASF_Spec", 4), ("laszip encoded", 22204)}]

    assert other(vlrs_b) == other(vlrs_a), "VLRs not kept (user id, record id, description and payload, in order)"
    old_eb = next((v[3] for v in vlrs_a if (v[0], v[1]) == ("LASF_Spec", 4)), b"")
    new_eb = [v[3] for v in vlrs_b if (v[0], v[1]) == ("LASF_Spec", 4)]
    assert len(new_eb) == 1, "one extra-bytes VLR (LASF_Spec / 4)"
    assert new_eb[0][:len(old_eb)] == old_eb, "the file's own extra-byte descriptors are kept, ours after them"
    expected = ADDED + ([("OrientConfidence", 9)] if oriented else [])
    assert extra_bytes_names(new_eb[0][len(old_eb):]) == expected

    a, b = laspy.read(src), laspy.read(dst)
    assert b.header.point_count == a.header.point_count == len(b.points)
    assert b.header.version == a.header.version and b.header.point_format.id == a.header.point_format.id
    np.testing.assert_array_equal(b.header.scales, a.header.scales)
    np.testing.assert_array_equal(b.header.offsets, a.header.offsets)
    names = list(a.point_format.dimension_names)
    assert list(b.point_format.dimension_names)[:len(names)] == names
    for name in names:
        np.testing.assert_array_equal(np.asarray(b[name]), np.asarray(a[name]), err_msg=name)
    size_a, size_b = a.points.array.dtype.itemsize, b.points.array.dtype.itemsize
    rec_a = np.frombuffer(a.points.array.tobytes(), np.uint8).reshape(-1, size_a)
    rec_b = np.frombuffer(b.points.array.tobytes(), np.uint8).reshape(-1, size_b)
    assert size_b == size_a + 4 * 3 + 1 + 4 + (4 if oriented else 0)
    assert np.array_equal(rec_b[:, :size_a], rec_a), "point records not kept byte for byte"
    normals = np.stack([b.NormalX, b.NormalY, b.NormalZ], 1)
    assert normals.dtype == np.float32
    assert_unit(normals, Path(dst).name)
    assert b.Sharp.dtype == np.uint8 and set(np.unique(b.Sharp)) <= {0, 1}
    assert np.all((b.SharpProbability >= 0) & (b.SharpProbability <= 1))
    if oriented:
        assert np.all((b.OrientConfidence >= 0) & (b.OrientConfidence <= 1))
    return b


def survey_laz(path, version="1.2", point_format=3, evlr=False, density=1):
    """Aerial-lidar-like points in UTM (x ~ 636,000, y ~ 850,000, centimetre scale): a ground plane with a
    box-shaped building on it, with intensity, classification, GPS time and colour; `density` times 4,500 points."""
    rng = np.random.default_rng(11)
    g = rng.uniform(0, 40, size=(2500 * density, 2))
    ground = np.column_stack([g, 0.02 * g[:, 0] + rng.normal(0, 0.005, len(g))])
    ground = ground[~((np.abs(g[:, 0] - 20) < 6.5) & (np.abs(g[:, 1] - 20) < 5.5))]
    box = box_faces(rng, 1500 * density, (20.0, 20.0, 4.0), (6.0, 5.0, 4.0))
    box = box[box[:, 2] > 0.2]
    m = 700 * density
    roof = np.column_stack([rng.uniform(14, 26, m), rng.uniform(15, 25, m), np.full(m, 8.0)])
    local = np.concatenate([ground, box, roof])
    header = laspy.LasHeader(point_format=point_format, version=version)
    header.scales = np.array([0.01, 0.01, 0.01])
    header.offsets = np.array([636000.0, 850000.0, 0.0])
    header.generating_software = "survey test"
    header.vlrs.append(laspy.VLR(user_id="geoattn test", record_id=7, description="kept as it was",
                                 record_data=b"\x01\x02\x03 any bytes"))
    if point_format >= 6:
        header.global_encoding.wkt = True  # as LAS 1.4 requires of point formats 6-10
    if evlr:
        header.evlrs = VLRList([laspy.VLR(user_id="geoattn test", record_id=8, description="an EVLR",
                                          record_data=bytes(range(200)))])
    las = laspy.LasData(header)
    las.x = 636000.0 + 123.0 + local[:, 0]
    las.y = 850000.0 + 456.0 + local[:, 1]
    las.z = 120.0 + local[:, 2]
    n = len(local)
    las.intensity = rng.integers(0, 65535, n, dtype=np.uint16)
    las.classification = np.where(local[:, 2] < 0.5, 2, 6).astype(np.uint8)
    las.gps_time = 3.0e8 + np.sort(rng.uniform(0, 60, n))
    las.red, las.green, las.blue = (rng.integers(0, 65535, n, dtype=np.uint16) for _ in range(3))
    las.return_number = np.ones(n, np.uint8)
    las.number_of_returns = np.ones(n, np.uint8)
    las.point_source_id = np.full(n, 17, np.uint16)
    las.write(str(path), laz_backend=laspy.LazBackend.Lazrs if str(path).endswith(".laz") else None)
    return local


def test_laspy_laz_consistent_orientation(tmp_path, server):
    src, dst = tmp_path / "survey.laz", tmp_path / "out.laz"
    local = survey_laz(src)
    predict(src, dst, "--model", "pca", "--orient", "consistent")
    b = check_las(src, dst, oriented=True)
    # The ground, away from the building, is one surface: one sign for all of its normals.
    far = (local[:, 2] < 0.5) & ((np.abs(local[:, 0] - 20) > 9) | (np.abs(local[:, 1] - 20) > 8))
    nz = np.asarray(b.NormalZ)[far]
    assert np.mean(np.abs(nz) > 0.95) > 0.97
    assert max(np.mean(nz > 0), np.mean(nz < 0)) > 0.99, "the ground's normals are not consistently oriented"

    status, ctype, body = post(server, src.read_bytes(), "application/vnd.laszip", "model=pca&orient=consistent")
    assert status == 200, body[:500]
    assert ctype == "application/vnd.laszip"
    (tmp_path / "answer.laz").write_bytes(body)
    answer = check_las(src, tmp_path / "answer.laz", oriented=True)
    assert "NormalX" in answer.point_format.dimension_names
    np.testing.assert_array_equal(answer.NormalX, b.NormalX)


@pytest.mark.parametrize("ext", [".las", ".laz"])
@pytest.mark.parametrize("evlr", [False, True], ids=["no_evlr", "evlr"])
def test_las_1_4(ext, evlr, tmp_path):
    """LAS 1.4, point format 7 (64-bit point counts), with an EVLR after the points or without."""
    src, dst = tmp_path / f"survey14{ext}", tmp_path / f"out14{ext}"
    survey_laz(src, version="1.4", point_format=7, evlr=evlr)
    assert [(v.user_id, v.record_id) for v in laspy.read(src).header.evlrs] == ([("geoattn test", 8)] if evlr else [])
    predict(src, dst, "--model", "pca")
    check_las(src, dst, oriented=False)
    expected = [("geoattn test", 8, bytes(range(200)))] if evlr else []
    assert [(v.user_id, v.record_id, v.record_data) for v in laspy.read(dst).header.evlrs] == expected


def same_normals(a, b):
    """Share of points whose normals in a and b are the same line, the same way."""
    return float(np.mean(np.sum(np.asarray(a, np.float64) * np.asarray(b, np.float64), 1) > 0.9999))


@pytest.mark.parametrize("ext", [".las", ".laz"])
def test_las_over_the_memory_limit_is_written_again_chunk_by_chunk(ext, tmp_path):
    """A LAS 1.4 with an EVLR, read and written out of core: every header field, VLR, EVLR and record as it was, and
    the whole run's normals. Their signs on this open terrain are the whole run's where both runs are sure of them:
    an open ground is seen from outside on both sides, and where a chunk cannot tell, its answer says so."""
    src, whole, chunked = tmp_path / f"survey{ext}", tmp_path / f"whole{ext}", tmp_path / f"chunked{ext}"
    survey_laz(src, version="1.4", point_format=7, evlr=True, density=120)
    args = ("--model", "pca", "--orient", "consistent", "--memory-limit")
    assert " chunks " not in predict(src, whole, *args, "64Gi").stderr
    run = predict(src, chunked, *args, "160M")
    assert " chunks " in run.stderr, run.stderr
    a, b = check_las(src, whole, oriented=True), check_las(src, chunked, oriented=True)
    na, nb = np.stack([a.NormalX, a.NormalY, a.NormalZ], 1), np.stack([b.NormalX, b.NormalY, b.NormalZ], 1)
    cos = np.sum(na.astype(np.float64) * nb, 1)
    assert np.mean(np.abs(cos) > 0.9999) > 0.995, "pca's normals are the whole run's lines"
    sure = (np.asarray(a.OrientConfidence) >= 0.3) & (np.asarray(b.OrientConfidence) >= 0.3)
    assert sure.mean() > 0.5 and np.mean(cos[sure] > 0) > 0.99, f"{np.mean(cos[sure] > 0):.4%} of sure signs agree"
    assert [(v.user_id, v.record_id, v.record_data) for v in laspy.read(chunked).header.evlrs] == [
        ("geoattn test", 8, bytes(range(200)))]


def test_e57_over_the_memory_limit_is_written_again_chunk_by_chunk(tmp_path):
    """Three posed scans of 200,000 points, read and written out of core with orient=sensor: libE57Format reads every
    node and value as it was, each scan's normals face its own sensor, and they are the whole run's."""
    src, whole, chunked = tmp_path / "scans.e57", tmp_path / "whole.e57", tmp_path / "chunked.e57"
    three_scans(src, per_scan=200_000)
    args = ("--model", "pca", "--orient", "sensor", "--memory-limit")
    assert " chunks " not in predict(src, whole, *args, "64Gi").stderr
    run = predict(src, chunked, *args, "160M")
    assert " chunks " in run.stderr, run.stderr
    check_three_scans(src, chunked)
    a, b = pye57.E57(str(whole)), pye57.E57(str(chunked))
    for i in range(3):
        agree = same_normals(e57_normals(a, i), e57_normals(b, i))
        assert agree > 0.999, f"scan {i}: {agree:.4%} of the normals as the whole run's"


def test_an_answer_that_cannot_be_written_out_of_core_is_not_left_half_written(tmp_path):
    """The disk fills (here: the process may write no file over 12 MiB) while the answer is written: the run fails
    naming the answer, and no truncated answer is left for a reader to take for a whole one."""
    import resource
    import signal

    src, dst = tmp_path / "survey.laz", tmp_path / "answer.ply"
    survey_laz(src, density=120)

    def small_files():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (12 << 20, 12 << 20))

    run = subprocess.run([str(BINARY), "predict", str(src), "-o", str(dst), "--models-dir", str(REPO / "models"),
                          "--model", "pca", "--memory-limit", "160M"], capture_output=True, text=True, timeout=300,
                         preexec_fn=small_files)
    assert run.returncode not in (0, 101), run.stderr
    assert f"{dst}: File too large" in run.stderr, run.stderr
    assert not dst.exists()


@pytest.mark.parametrize("name", REAL_LAS)
def test_real_las_round_trips(name, tmp_path):
    src = shared(f"las/{name}")
    dst = tmp_path / f"out{src.suffix}"
    predict(src, dst, "--model", "pca")
    b = check_las(src, dst, oriented=False)
    if name == "extrabytes.laz":
        assert {"Colors", "Reserved", "Flags", "Intensity", "Time"} <= set(b.point_format.extra_dimension_names)


def test_real_las_over_http(server, tmp_path):
    for name in ("autzen.las", "autzen.laz"):
        src = shared(f"las/{name}")
        for accept in (None, "*/*"):
            status, ctype, body = post(server, src.read_bytes(), MIME[src.suffix], "model=pca", accept=accept)
            assert status == 200, body[:500]
            assert ctype == MIME[src.suffix]
            (tmp_path / name).write_bytes(body)
            check_las(src, tmp_path / name, oriented=False)
        status, ctype, body = post(server, src.read_bytes(), MIME[src.suffix], "model=pca", accept="application/json")
        assert status == 200 and ctype.startswith("application/json")
        assert json.loads(body)["points"] == 106


# ---------------------------------------------------------------------------------------------------------------
# PCD


PCD_VIEWPOINT = np.array([3.0, -2.0, 1.5])
PCD_ADDED = ["normal_x", "normal_y", "normal_z", "sharp", "sharp_probability", "orient_confidence"]


def sensor_pcd(path, encoding, organized=False):
    """A depth-sensor-like cloud: a sphere cap and a box in front of the VIEWPOINT, with intensity; organized
    clouds get rows of NaN points (no return), as PCL writes them."""
    rng = np.random.default_rng(3)
    local = np.concatenate([sphere_cap(rng, 1200, (0.5, 0.2, 4.0), 1.0),
                            box_faces(rng, 1200, (-2.0, 1.0, 5.0), (0.8, 0.8, 0.8))])
    pts = (local + PCD_VIEWPOINT).astype(np.float32)
    width = height = None
    if organized:
        width, height = 50, 50
        nan = np.full((width * height - len(pts), 3), np.nan, np.float32)
        pts = np.concatenate([pts, nan])
        pts = pts[rng.permutation(len(pts))]
    intensity = rng.uniform(0, 255, len(pts)).astype(np.float32)
    pc = pypcd4.PointCloud.from_points([pts[:, 0], pts[:, 1], pts[:, 2], intensity], ("x", "y", "z", "intensity"),
                                       (np.float32,) * 4)
    pc.metadata.viewpoint = (*PCD_VIEWPOINT, 1, 0, 0, 0)
    if organized:
        pc.metadata.width, pc.metadata.height = width, height
    pc.save(str(path), encoding=pypcd4.Encoding(encoding))
    return pts


def pcd_header(data):
    lines = []
    for line in data.split(b"\n"):
        lines.append(line.decode())
        if line.startswith(b"DATA"):
            return lines
    raise AssertionError("no DATA line")


def check_pcd(src, dst, encoding):
    ha, hb = pcd_header(Path(src).read_bytes()), pcd_header(Path(dst).read_bytes())
    assert len(ha) == len(hb)
    extra = {"FIELDS": " ".join(PCD_ADDED), "SIZE": "4 4 4 1 4 4", "TYPE": "F F F U F F", "COUNT": "1 1 1 1 1 1"}
    for la, lb in zip(ha, hb):
        key = la.split()[0]
        assert lb == (f"{la} {extra[key]}" if key in extra else la), f"{la!r} -> {lb!r}"
    assert hb[-1] == f"DATA {encoding}"
    a, b = pypcd4.PointCloud.from_path(str(src)), pypcd4.PointCloud.from_path(str(dst))
    assert list(b.fields) == list(a.fields) + PCD_ADDED
    for field in a.fields:
        np.testing.assert_array_equal(b.numpy((field,))[:, 0], a.numpy((field,))[:, 0], err_msg=field)
    if encoding == "ascii":
        # Each record's own tokens first, as they were written.
        rows_a = Path(src).read_text().split("\n")[len(ha):]
        rows_b = Path(dst).read_text().split("\n")[len(hb):]
        rows_a, rows_b = [r for r in rows_a if r.strip()], [r for r in rows_b if r.strip()]
        assert len(rows_a) == len(rows_b)
        assert all(rb.split()[:4] == ra.split() for ra, rb in zip(rows_a, rows_b))
    pts = a.numpy(("x", "y", "z")).astype(np.float64)
    normals = b.numpy(("normal_x", "normal_y", "normal_z")).astype(np.float64)
    finite = np.all(np.isfinite(pts), 1)
    assert np.all(np.isnan(normals[~finite])), "points without coordinates get NaN normals"
    assert_unit(normals[finite], Path(dst).name)
    facing = share_facing(normals[finite], pts[finite], PCD_VIEWPOINT)
    assert facing >= 0.99, f"{facing:.1%} of normals face the VIEWPOINT"
    sharp = b.numpy(("sharp",))[:, 0]
    assert set(np.unique(sharp[finite])) <= {0, 1}


@pytest.mark.parametrize("encoding,organized", [("binary", False), ("ascii", False), ("binary_compressed", False),
                                                ("binary_compressed", True), ("binary", True)])
def test_pcd_sensor_orientation(encoding, organized, tmp_path):
    src, dst = tmp_path / f"in_{encoding}.pcd", tmp_path / "out.pcd"
    sensor_pcd(src, encoding, organized)
    if encoding == "binary_compressed":
        # pypcd4 writes it for real: LZF-compressed columns, their two sizes first
        data = src.read_bytes()
        body = data[data.index(b"DATA binary_compressed\n") + 23:]
        compressed, uncompressed = struct.unpack_from("<II", body)
        assert uncompressed == 16 * pypcd4.PointCloud.from_path(str(src)).points and compressed < uncompressed
    predict(src, dst, "--model", "pca", "--orient", "sensor")
    check_pcd(src, dst, encoding)


def test_pcd_over_http(server, tmp_path):
    src = tmp_path / "in.pcd"
    sensor_pcd(src, "binary_compressed", organized=True)
    status, ctype, body = post(server, src.read_bytes(), "application/x-pcd", "model=pca&orient=sensor")
    assert status == 200, body[:500]
    assert ctype == "application/x-pcd"
    (tmp_path / "answer.pcd").write_bytes(body)
    check_pcd(src, tmp_path / "answer.pcd", "binary_compressed")


# ---------------------------------------------------------------------------------------------------------------
# Files that must be refused


def _las_with_count(data, count):
    return data[:107] + struct.pack("<I", count) + data[111:]


def _las_cut(data):
    offset, length = struct.unpack_from("<I", data, 96)[0], struct.unpack_from("<H", data, 105)[0]
    return data[:offset + 50 * length + 7]  # in the middle of the 51st record


def _pcd_points(encoding, points, width=None):
    def make(tmp_path):
        src = tmp_path / "lying.pcd"
        sensor_pcd(src, encoding)
        data = src.read_bytes()
        n = pypcd4.PointCloud.from_path(str(src)).points
        data = data.replace(f"\nPOINTS {n}\n".encode(), f"\nPOINTS {points(n)}\n".encode(), 1)
        if width:
            data = data.replace(f"\nWIDTH {n}\n".encode(), f"\nWIDTH {width(n)}\n".encode(), 1)
        return data
    return make


def _read(path):
    return lambda tmp_path: shared(path).read_bytes()


BAD = [
    # (case, bytes, extension, HTTP status and error kinds accepted, CLI stderr mentions)
    ("corrupt_crc", _read("e57/corrupt_crc.e57"), ".e57", {(400, "malformed_input")}, "E57"),
    ("empty_pc", _read("e57/empty_pc.e57"), ".e57", {(422, "empty_cloud")}, "empty"),
    ("truncated_las", lambda t: _las_cut(shared("las/autzen.las").read_bytes()), ".las", {(400, "malformed_input")},
     "LAS"),
    ("truncated_laz", lambda t: (lambda d: d[:len(d) * 2 // 3])(shared("las/autzen.laz").read_bytes()), ".laz",
     {(400, "malformed_input")}, "LAS"),
    ("inflated_count_las", lambda t: _las_with_count(shared("las/autzen.las").read_bytes(), 4_000_000_000), ".las",
     {(400, "malformed_input"), (413, "too_many_points")}, "LAS"),
    ("inflated_count_laz", lambda t: _las_with_count(shared("las/autzen.laz").read_bytes(), 4_000_000_000), ".laz",
     {(400, "malformed_input"), (413, "too_many_points")}, "LAS"),
    # POINTS (and WIDTH) more than the data holds
    ("pcd_points_beyond_data_binary", _pcd_points("binary", lambda n: n + 1000, lambda n: n + 1000), ".pcd",
     {(400, "malformed_input")}, "PCD"),
    ("pcd_points_beyond_data_ascii", _pcd_points("ascii", lambda n: n + 1, lambda n: n + 1), ".pcd",
     {(400, "malformed_input")}, "PCD"),
    ("pcd_points_beyond_data_compressed", _pcd_points("binary_compressed", lambda n: 2 * n, lambda n: 2 * n), ".pcd",
     {(400, "malformed_input")}, "PCD"),
    # POINTS other than WIDTH x HEIGHT (PCL's reader refuses these)
    ("pcd_points_not_width_by_height", _pcd_points("binary", lambda n: n - 300), ".pcd", {(400, "malformed_input")},
     "PCD"),
]


@pytest.mark.parametrize("case,make,ext,expected,mention", BAD, ids=[b[0] for b in BAD])
def test_bad_files_are_refused(case, make, ext, expected, mention, server, tmp_path):
    data = make(tmp_path)
    status, ctype, body = post(server, data, MIME[ext], "model=pca")
    assert status != 200, f"{case}: answered 200"
    assert ctype.startswith("application/json"), (status, ctype, body[:300])
    kind = json.loads(body)["error"]["kind"]
    assert (status, kind) in expected, f"{case}: {status} {kind}: {body[:300]}"
    src = tmp_path / f"bad{ext}"
    src.write_bytes(data)
    run = predict(src, tmp_path / f"out{ext}", "--model", "pca", check=False)
    assert run.returncode not in (0, 101) and run.returncode > 0, f"{case}: exit {run.returncode}: {run.stderr}"
    assert "panicked" not in run.stderr
    assert mention in run.stderr, f"{case}: {run.stderr!r}"
    assert not (tmp_path / f"out{ext}").exists() or (tmp_path / f"out{ext}").stat().st_size == 0


def test_sensor_orientation_needs_sensors(server, tmp_path):
    """LAS carries no sensor positions: orient=sensor is refused, naming `sensor`."""
    src = shared("las/autzen.las")
    status, ctype, body = post(server, src.read_bytes(), "application/vnd.las", "model=pca&orient=sensor")
    assert status == 400, body[:300]
    error = json.loads(body)["error"]
    assert error["kind"] == "invalid_parameter" and "sensor" in error["message"]
    run = predict(src, tmp_path / "out.las", "--model", "pca", "--orient", "sensor", check=False)
    assert run.returncode not in (0, 101) and run.returncode > 0 and "sensor" in run.stderr, run.stderr
