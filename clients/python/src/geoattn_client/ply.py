"""PLY, the one format both ends share: the server answers HTTP predictions in binary PLY, and users keep
their clouds in it. numpy only (no plyfile dependency).

`decode` reads the vertex element of ASCII and binary (either endianness) files, with any property order, any
scalar types and extra elements (faces) before or after it: so also the server's answers for scanner files,
whose x y z are double when the file's coordinates are far from zero and which have a `uint scan` after them
for an E57 of several scans. `encode` writes the layout the server writes for plain clouds:
`x y z [nx ny nz] [sharp (uchar) sharp_probability (float)] [orient_confidence (float)]`, binary little-endian.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


MEDIA_TYPE = "application/x-ply"


class PlyError(ValueError):
    """The bytes are not a PLY file this reader understands."""


@dataclass
class _Property:
    name: str
    dtype: str
    list_count: str | None = None  # set for `property list <count> <item> name`


@dataclass
class _Element:
    name: str
    count: int
    properties: list[_Property]

    @property
    def has_lists(self) -> bool:
        return any(p.list_count for p in self.properties)


def _header(data: bytes) -> tuple[str, list[_Element], int]:
    if not data.startswith(b"ply"):
        raise PlyError("not a PLY file (no `ply` magic)")
    end = data.find(b"end_header")
    if end < 0:
        raise PlyError("no end_header")
    body = data.index(b"\n", end) + 1
    fmt = ""
    elements: list[_Element] = []
    for raw in data[:end].decode("ascii", "replace").splitlines()[1:]:
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            elements.append(_Element(words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise PlyError("property before any element")
            if words[1] == "list":
                elements[-1].properties.append(_Property(words[4], _type(words[3]), _type(words[2])))
            else:
                elements[-1].properties.append(_Property(words[2], _type(words[1])))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise PlyError(f"unknown PLY format {fmt!r}")
    return fmt, elements, body


def _type(name: str) -> str:
    try:
        return _TYPES[name]
    except KeyError:
        raise PlyError(f"unknown PLY property type {name!r}") from None


def decode(data: bytes) -> dict[str, npt.NDArray[np.generic]]:
    """The vertex element's scalar properties, by name (list properties of vertices are skipped)."""
    fmt, elements, offset = _header(data)
    if not any(e.name == "vertex" for e in elements):
        raise PlyError("no vertex element")
    if fmt == "ascii":
        return _decode_ascii(data[offset:], elements)
    order = "<" if fmt == "binary_little_endian" else ">"
    for element in elements:
        if element.name == "vertex":
            return _binary_rows(data, offset, element, order)[0]
        offset = _binary_rows(data, offset, element, order)[1]
    raise AssertionError("unreachable")


def _binary_rows(data: bytes, offset: int, element: _Element, order: str
                 ) -> tuple[dict[str, npt.NDArray[np.generic]], int]:
    """The element's scalar columns and the offset after it."""
    if not element.has_lists:
        dtype = np.dtype([(p.name, order + p.dtype) for p in element.properties])
        size = dtype.itemsize * element.count
        if offset + size > len(data):
            raise PlyError(f"element {element.name}: {element.count} rows need {size} bytes, "
                           f"{len(data) - offset} are left")
        rows = np.frombuffer(data, dtype=dtype, count=element.count, offset=offset)
        return {p.name: rows[p.name].astype(p.dtype) for p in element.properties}, offset + size
    # Rows of varying length (faces): walked one by one; only scalar columns are kept.
    columns: dict[str, list[float]] = {p.name: [] for p in element.properties if not p.list_count}
    try:
        for _ in range(element.count):
            for p in element.properties:
                if p.list_count:
                    n = int(np.frombuffer(data, order + p.list_count, 1, offset)[0])
                    offset += np.dtype(p.list_count).itemsize + n * np.dtype(p.dtype).itemsize
                else:
                    columns[p.name].append(np.frombuffer(data, order + p.dtype, 1, offset)[0])
                    offset += np.dtype(p.dtype).itemsize
    except ValueError:
        raise PlyError(f"element {element.name} is cut short") from None
    types = {p.name: p.dtype for p in element.properties}
    return {k: np.asarray(v, dtype=types[k]) for k, v in columns.items()}, offset


def _decode_ascii(body: bytes, elements: list[_Element]) -> dict[str, npt.NDArray[np.generic]]:
    lines = iter(body.decode("ascii", "replace").splitlines())
    for element in elements:
        rows = [next(lines, "").split() for _ in range(element.count)]
        if element.name != "vertex":
            continue
        if element.has_lists:
            # Scalars are those before the first list, the only ones whose column is fixed.
            scalars = []
            for p in element.properties:
                if p.list_count:
                    break
                scalars.append(p)
        else:
            scalars = element.properties
        try:
            table = np.array([r[:len(scalars)] for r in rows], dtype=np.float64).reshape(len(rows), len(scalars))
        except ValueError:
            raise PlyError("vertex rows are short or not numbers") from None
        return {p.name: table[:, i].astype(p.dtype) for i, p in enumerate(scalars)}
    raise AssertionError("unreachable")


def points_of(vertex: dict[str, npt.NDArray[np.generic]]) -> npt.NDArray[np.float32] | npt.NDArray[np.float64]:
    """The (N, 3) x, y, z columns of a decoded vertex element: float64 where the file keeps them in double (as
    the server writes a cloud whose coordinates are far from zero), float32 otherwise."""
    try:
        columns = [vertex["x"], vertex["y"], vertex["z"]]
    except KeyError as e:
        raise PlyError(f"the vertex element has no {e.args[0]!r} property") from None
    stacked = np.stack(columns, axis=1)
    if any(c.dtype == np.float64 for c in columns):
        return stacked.astype(np.float64)
    return stacked.astype(np.float32)


def encode(points: npt.ArrayLike, normals: npt.ArrayLike | None = None, sharp: npt.ArrayLike | None = None,
           sharp_probability: npt.ArrayLike | None = None, orient_confidence: npt.ArrayLike | None = None) -> bytes:
    """Binary little-endian PLY with the columns given (sharp labels and probabilities go together:
    a missing one is derived from the other, probability 1.0/0.0 for labels alone, label p >= 0.5 for
    probabilities alone)."""
    xyz = np.asarray(points, dtype="<f4").reshape(-1, 3)
    n = len(xyz)
    fields: list[tuple[str, str]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if sharp is not None or sharp_probability is not None:
        fields += [("sharp", "u1"), ("sharp_probability", "<f4")]
    if orient_confidence is not None:
        fields += [("orient_confidence", "<f4")]
    rows = np.empty(n, dtype=np.dtype(fields))
    rows["x"], rows["y"], rows["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    if normals is not None:
        nrm = np.asarray(normals, dtype="<f4").reshape(n, 3)
        rows["nx"], rows["ny"], rows["nz"] = nrm[:, 0], nrm[:, 1], nrm[:, 2]
    if sharp is not None or sharp_probability is not None:
        prob = (np.asarray(sharp_probability, dtype="<f4").reshape(n) if sharp_probability is not None
                else np.asarray(sharp, dtype=bool).reshape(n).astype("<f4"))
        labels = np.asarray(sharp, dtype=bool).reshape(n) if sharp is not None else prob >= 0.5
        rows["sharp"], rows["sharp_probability"] = labels, prob
    if orient_confidence is not None:
        rows["orient_confidence"] = np.asarray(orient_confidence, dtype="<f4").reshape(n)
    header = ["ply", "format binary_little_endian 1.0", "comment written by geoattn-client",
              f"element vertex {n}"]
    types = {"<f4": "float", "u1": "uchar"}
    header += [f"property {types[t]} {name}" for name, t in fields]
    header.append("end_header\n")
    return "\n".join(header).encode("ascii") + rows.tobytes()
