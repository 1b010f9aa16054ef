"""Reading the vertex element of PLY files (ASCII and binary), with errors that name the problem; writing
clouds, meshes and points as PLY files that other readers take whole (Open3D and plyfile are tested).

Only the vertex element is read; it must be the first element of the file, as in scanner output and in
the PLY files scanfuse writes. Other elements (faces, range grids) after it are ignored, except by
:func:`read_ply_mesh`, which also reads a triangle ``face`` element.

Clouds with uncertainty (:func:`write_cloud_ply` / :func:`read_cloud_ply`) are binary little-endian with
vertex properties ``x y z nx ny nz confidence fidelity count cxx cxy cxz cyy cyz czz``: float32 except count
(int32: Open3D's reader skips uint32 properties; files written before that, with a uint32 count, still read);
positions in metres, the noise covariance Omega_i (Sec. 4 of the paper) as its six unique entries in square
metres, confidence 1 - d lambda_i (Sec. 3.2), fidelity the sum of weights W (Sec. 6.2).

The writers take a path or a binary stream (an open file, ``io.BytesIO``).
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ingest.errors import DatasetError

if TYPE_CHECKING:
    from fusion import CloudSnapshot

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_HEAD_BLOCK = 1 << 16  # bytes read at a time while looking for end_header
_ROWS_PER_BLOCK = 16_384  # binary vertices converted a block at a time, in cache for every column: ~2x faster

PlyTarget = str | os.PathLike[str] | BinaryIO
"""Where the writers put a file: a path, or a binary stream written from its current position (not closed)."""


class PlyError(DatasetError):
    """A PLY file that cannot be read; the message names the file and the problem."""


@dataclass(frozen=True)
class _Head:
    """A PLY header: its lines after ``ply`` (as text), and where the body starts and ends (bytes)."""

    lines: list[str]
    body_offset: int
    file_size: int

    @property
    def body_size(self) -> int:
        return self.file_size - self.body_offset


def _read_head(path: Path, file: BinaryIO) -> _Head:
    """The header of the open ``file``, read up to the line with ``end_header``; the file is left after it."""
    data = bytearray()
    end = newline = -1
    while newline < 0:
        block = file.read(_HEAD_BLOCK)
        if not block:
            break
        start = max(0, len(data) - len(b"end_header"))  # where the new block could complete a match
        data += block
        if not data.startswith(b"ply"[: len(data)]):
            break
        if end < 0:
            end = data.find(b"end_header", start)
        if end >= 0:
            newline = data.find(b"\n", max(end, start))
    if not data.startswith(b"ply") or end < 0:
        raise PlyError(f"{path}: not a PLY file (no 'ply' magic or no 'end_header')")
    body_offset = newline + 1 if newline >= 0 else len(data)  # nothing after end_header: an empty body
    file.seek(body_offset)
    lines = data[:end].decode("ascii", errors="replace").splitlines()[1:]
    return _Head(lines, body_offset, os.fstat(file.fileno()).st_size)


def read_ply_vertices(path: str | Path) -> dict[str, NDArray[np.float64]]:
    """Vertex properties of a PLY file as float64 arrays of length N, keyed by property name."""
    path = Path(path)
    try:
        with path.open("rb") as file:
            head = _read_head(path, file)
            fmt, count, props = _parse_header(path, head.lines)
            if count > head.body_size:  # every vertex takes a byte at least
                raise PlyError(
                    f"{path}: truncated: header declares {count} vertices, the file has {head.body_size} bytes of data"
                )
            if fmt == "ascii":
                return _ascii_vertices(path, file.read(), count, props)
            return _binary_vertices(path, file, fmt, count, props, head.body_size)
    except OSError as exc:
        raise PlyError(f"{path}: cannot read: {exc.strerror}") from None


def _ascii_vertices(path: Path, body: bytes, count: int, props: list[tuple[str, str]]) -> dict[str, NDArray[Any]]:
    lines = [line for line in body.split(b"\n", count)[:count] if line.strip()]
    if len(lines) < count:
        raise PlyError(f"{path}: header declares {count} vertices but the file has {len(lines)} lines")
    try:
        table = (
            np.loadtxt(lines, dtype=np.float64, ndmin=2, usecols=range(len(props)))
            if count
            else np.empty((0, len(props)))  # loadtxt warns on no data
        )
    except ValueError as exc:
        raise PlyError(f"{path}: malformed vertex data: {exc}") from None
    if table.shape != (count, len(props)):
        raise PlyError(f"{path}: expected {count} vertices of {len(props)} values, got {table.shape}")
    # Values take the declared type's precision, as in a binary file of the same header.
    for i, (name, code) in enumerate(props):
        if np.dtype(code).kind in "iu" and not np.isfinite(table[:, i]).all():
            raise PlyError(f"{path}: integer property {name!r} holds NaN or infinite values")
    with np.errstate(invalid="ignore", over="ignore"):  # out-of-range values wrap as in a binary file
        return {name: table[:, i].astype(code).astype(np.float64) for i, (name, code) in enumerate(props)}


def _binary_vertices(
    path: Path, file: io.BufferedReader, fmt: str, count: int, props: list[tuple[str, str]], body_size: int
) -> dict[str, NDArray[Any]]:
    order = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(name, order + code) for name, code in props])
    if body_size < count * dtype.itemsize:
        raise PlyError(f"{path}: truncated: {count} vertices need {count * dtype.itemsize} bytes, found {body_size}")
    records = np.empty(count, dtype=dtype)  # the body is read straight into it: no bytes copy to slice
    if file.readinto(records.view(np.uint8).data) != records.nbytes:
        raise PlyError(f"{path}: truncated while reading: the file shrank")
    columns = {name: np.empty(count) for name, _ in props}
    with np.errstate(invalid="ignore"):  # signalling NaNs become quiet ones (refused later where not allowed)
        for start in range(0, count, _ROWS_PER_BLOCK):
            block = records[start : start + _ROWS_PER_BLOCK]
            for name, column in columns.items():
                column[start : start + _ROWS_PER_BLOCK] = block[name]
    return columns


def read_ply_points(path: str | Path) -> NDArray[np.float64]:
    """The (N, 3) vertex positions of a PLY file."""
    v = read_ply_vertices(path)
    return np.stack([v["x"], v["y"], v["z"]], axis=1)


def _parse_header(path: Path, header: list[str]) -> tuple[str, int, list[tuple[str, str]]]:
    """(format, vertex count, [(name, numpy type code)] of the vertex properties) of the header's lines."""
    fmt = ""
    count = -1
    props: list[tuple[str, str]] = []
    element = None
    for line in header:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1] if len(words) > 1 else ""
        elif words[0] == "element":
            if element is None and (len(words) < 3 or words[1] != "vertex"):
                raise PlyError(f"{path}: the first element must be 'vertex', found {line.strip()!r}")
            element = words[1] if len(words) > 1 else ""
            if element == "vertex":
                try:
                    count = int(words[2])
                except (IndexError, ValueError):
                    raise PlyError(f"{path}: bad vertex count in {line.strip()!r}") from None
        elif words[0] == "property" and element == "vertex":
            if len(words) != 3 or words[1] == "list":
                raise PlyError(f"{path}: unsupported vertex property {line.strip()!r}")
            if words[1] not in _TYPES:
                raise PlyError(f"{path}: unknown property type {words[1]!r}")
            if any(name == words[2] for name, _ in props):
                raise PlyError(f"{path}: vertex property {words[2]!r} is declared twice")
            props.append((words[2], _TYPES[words[1]]))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise PlyError(f"{path}: unknown PLY format {fmt!r}")
    if count < 0:
        raise PlyError(f"{path}: no vertex element")
    for axis in ("x", "y", "z"):
        if all(name != axis for name, _ in props):
            raise PlyError(f"{path}: vertex element has no '{axis}' property")
    return fmt, count, props


# --- Writing ----------------------------------------------------------------------------------------------------


def _write_ply(target: PlyTarget, header: list[str], *payload: bytes) -> None:
    """Write the header lines (``ply``, format, comments, elements; ``end_header`` is added) and the body."""
    head = ("\n".join([*header, "end_header"]) + "\n").encode("ascii")
    if isinstance(target, str | os.PathLike):
        with open(target, "wb") as file:
            file.writelines([head, *payload])
    else:
        target.writelines([head, *payload])


def _preamble(fmt: str, comment: str) -> list[str]:
    return ["ply", f"format {fmt} 1.0"] + [f"comment {line}" for line in comment.splitlines() if line]


def write_ply_points(target: PlyTarget, points: NDArray[np.float64], *, comment: str = "") -> None:
    """Write (N, 3) points as an ASCII PLY with float (float32) x y z, to a path or a binary stream."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    header = _preamble("ascii", comment)
    header += [f"element vertex {len(pts)}", "property float x", "property float y", "property float z"]
    # The float32 values, in 9 digits: enough to read back the same float32. (Formatting the float64 values
    # instead would round twice, and a reader's float32 would then differ from float32(value) by one ulp.)
    values = pts.astype(np.float32).tolist()
    body = "".join(f"{x:.9g} {y:.9g} {z:.9g}\n" for x, y, z in values)
    _write_ply(target, header, body.encode("ascii"))


# --- Clouds with normals, confidence, fidelity and covariances ------------------------------------------------

# The vertex layout of write_cloud_ply, in order: float32 except count (int32). Covariance entries are the six
# unique entries of Omega_i (row-major upper triangle) in square metres, positions in metres.
CLOUD_PROPERTIES: tuple[tuple[str, str], ...] = (
    ("x", "float"), ("y", "float"), ("z", "float"),
    ("nx", "float"), ("ny", "float"), ("nz", "float"),
    ("confidence", "float"), ("fidelity", "float"), ("count", "int"),
    ("cxx", "float"), ("cxy", "float"), ("cxz", "float"), ("cyy", "float"), ("cyz", "float"), ("czz", "float"),
)  # fmt: skip
_NORMAL_NAMES = ("nx", "ny", "nz")
_COVARIANCE_NAMES = ("cxx", "cxy", "cxz", "cyy", "cyz", "czz")
_COVARIANCE_INDEX = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))
# The cloud's fields besides the positions, as write_cloud_ply's keywords name them and CloudSnapshot holds them.
_CLOUD_FIELDS = ("normals", "confidence", "fidelity", "count", "covariances")
# float32 storage: a PSD matrix may come back with eigenvalues down to about -1e-7 of its largest entry.
_FILE_PSD_TOLERANCE = 1e-5


@dataclass(frozen=True, eq=False)
class PlyCloud:
    """A point cloud read by :func:`read_cloud_ply`; fields absent from the file are None.

    points (N, 3) metres; normals (N, 3); covariances (N, 3, 3) noise covariances Omega_i in m^2 (None for a
    plain x y z file: the caller then applies its noise model); confidence (N,) in [0, 1]; fidelity (N,)
    fidelity weights W >= 0; count (N,) observations per point. All float64 except count (int64).
    """

    points: NDArray[np.float64]
    normals: NDArray[np.float64] | None
    covariances: NDArray[np.float64] | None
    confidence: NDArray[np.float64] | None
    fidelity: NDArray[np.float64] | None
    count: NDArray[np.int64] | None

    def __len__(self) -> int:
        return len(self.points)


def write_cloud_ply(
    target: PlyTarget,
    points: ArrayLike,
    *,
    normals: ArrayLike,
    confidence: ArrayLike,
    fidelity: ArrayLike,
    count: ArrayLike,
    covariances: ArrayLike,
    comment: str = "",
) -> None:
    """Write a cloud as binary little-endian PLY with the vertex properties of ``CLOUD_PROPERTIES``, to a path or
    a binary stream (an open file, ``io.BytesIO``).

    points (N, 3) and normals (N, 3) in metres / unit vectors; confidence (N,) in [0, 1]; fidelity (N,) >= 0;
    count (N,) integers in [0, 2^31); covariances (N, 3, 3) symmetric PSD in m^2. Everything is stored as
    float32 except count (int32). Raises ValueError (before writing anything) on wrong shapes, NaN/inf or
    values out of range.
    """
    pts = _float_array(points, "points", (-1, 3))
    n = len(pts)
    nrm = _float_array(normals, "normals", (n, 3))
    conf = _float_array(confidence, "confidence", (n,))
    fid = _float_array(fidelity, "fidelity", (n,))
    cnt = _float_array(count, "count", (n,))
    cov = _float_array(covariances, "covariances", (n, 3, 3))
    if ((conf < 0) | (conf > 1)).any():
        raise ValueError(f"confidence must lie in [0, 1]; row {int(np.flatnonzero((conf < 0) | (conf > 1))[0])}")
    if (fid < 0).any():
        raise ValueError(f"fidelity must be >= 0; row {int(np.flatnonzero(fid < 0)[0])} is negative")
    if (cnt < 0).any() or (cnt != np.round(cnt)).any() or (cnt >= 2.0**31).any():
        raise ValueError("count must hold integers in [0, 2^31)")
    problem = _covariance_problem(cov, tolerance=1e-9)
    if problem:
        raise ValueError(f"covariances {problem}")
    record = np.dtype([(name, "<i4" if kind == "int" else "<f4") for name, kind in CLOUD_PROPERTIES])
    table = np.empty(n, dtype=record)
    for axis, name in enumerate("xyz"):
        table[name] = pts[:, axis]
    for axis, name in enumerate(_NORMAL_NAMES):
        table[name] = nrm[:, axis]
    table["confidence"], table["fidelity"], table["count"] = conf, fid, cnt.astype(np.int32)
    for name, (i, j) in zip(_COVARIANCE_NAMES, _COVARIANCE_INDEX, strict=True):
        table[name] = cov[:, i, j]
    header = _preamble("binary_little_endian", comment)
    header += ["comment scanfuse cloud: positions m, covariances m^2 (Omega_i), fidelity = sum of weights W"]
    header += [f"element vertex {n}"] + [f"property {kind} {name}" for name, kind in CLOUD_PROPERTIES]
    _write_ply(target, header, table.tobytes())


def write_snapshot_ply(target: PlyTarget, snapshot: CloudSnapshot, *, step: int = 1, comment: str = "") -> None:
    """:func:`write_cloud_ply` of a fused cloud's cells (every ``step``-th one), to a path or a binary stream."""
    if step < 1:
        raise ValueError(f"step must be a positive integer, got {step}")
    rows = slice(None, None, step)
    fields = {name: np.asarray(getattr(snapshot, name))[rows] for name in _CLOUD_FIELDS}
    write_cloud_ply(target, np.asarray(snapshot.positions)[rows], comment=comment, **fields)


def read_cloud_ply(path: str | Path) -> PlyCloud:
    """Read a cloud PLY: the layout of :func:`write_cloud_ply`, or any vertex PLY with x y z.

    Each optional group is taken when present: normals (nx ny nz, all three), covariances (cxx cxy cxz cyy cyz
    czz, all six), confidence, fidelity, count; other properties are ignored. Raises PlyError naming the file
    when a group is only partly present (naming the missing properties), on NaN/inf, confidence outside [0, 1],
    negative fidelity, non-integer or negative count, or covariances that are not positive semi-definite.
    """
    path = Path(path)
    columns = read_ply_vertices(path)
    points = np.stack([columns["x"], columns["y"], columns["z"]], axis=1)
    _check_finite(path, points, "x y z")
    normals = _group(path, columns, _NORMAL_NAMES, "normal")
    covariances = None
    entries = _group(path, columns, _COVARIANCE_NAMES, "covariance")
    if entries is not None:
        covariances = np.empty((len(points), 3, 3))
        for column, (i, j) in enumerate(_COVARIANCE_INDEX):
            covariances[:, i, j] = covariances[:, j, i] = entries[:, column]
        problem = _covariance_problem(covariances, tolerance=_FILE_PSD_TOLERANCE)
        if problem:
            raise PlyError(f"{path}: covariances {problem}")
    confidence = columns.get("confidence")
    if confidence is not None:
        _check_finite(path, confidence, "confidence")
        bad = (confidence < 0) | (confidence > 1)
        if bad.any():
            raise PlyError(f"{path}: confidence outside [0, 1] at vertex {int(np.flatnonzero(bad)[0])}")
    fidelity = columns.get("fidelity")
    if fidelity is not None:
        _check_finite(path, fidelity, "fidelity")
        if (fidelity < 0).any():
            raise PlyError(f"{path}: negative fidelity at vertex {int(np.flatnonzero(fidelity < 0)[0])}")
    count = None
    if "count" in columns:
        raw = columns["count"]
        _check_finite(path, raw, "count")
        bad = (raw < 0) | (raw != np.round(raw))
        if bad.any():
            raise PlyError(f"{path}: count is not a non-negative integer at vertex {int(np.flatnonzero(bad)[0])}")
        count = raw.astype(np.int64)
    return PlyCloud(points, normals, covariances, confidence, fidelity, count)


def read_ply_mesh(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Vertices (V, 3) and triangles (F, 3) of a PLY mesh whose elements are ``vertex`` then ``face``.

    The face element must have one property, a list of vertex indices (``vertex_indices`` or
    ``vertex_index``), with three entries per face; elements after ``face`` are ignored. PlyError otherwise.
    """
    path = Path(path)
    vertices = read_ply_points(path)
    try:
        with path.open("rb") as file:
            head = _read_head(path, file)
            body = file.read()
    except OSError as exc:
        raise PlyError(f"{path}: cannot read: {exc.strerror}") from None
    formats = [line.split()[1:2] for line in head.lines if line.split()[:1] == ["format"]]
    fmt = formats[-1][0] if formats and formats[-1] else ""  # the last one, as _parse_header reads it
    elements = _elements(path, head.lines)
    if len(elements) < 2 or elements[1][0] != "face":
        raise PlyError(f"{path}: no 'face' element right after 'vertex'")
    _, n_faces, props = elements[1]
    if len(props) != 1 or len(props[0]) != 4 or props[0][0] != "list":
        raise PlyError(f"{path}: face element must have exactly one list property, found {props}")
    _, count_type, index_type, name = props[0]
    if name not in ("vertex_indices", "vertex_index") or count_type not in _TYPES or index_type not in _TYPES:
        raise PlyError(f"{path}: unsupported face property 'list {count_type} {index_type} {name}'")
    n_vertices = len(vertices)
    if n_faces > len(body):  # every face takes a byte at least
        raise PlyError(f"{path}: truncated: header declares {n_faces} faces, the file has {len(body)} bytes of data")
    if fmt == "ascii":
        sizes, faces = _ascii_faces(path, body, n_vertices, n_faces)
    else:
        vertex_props = elements[0][2]
        if any(p[0] == "list" or p[0] not in _TYPES for p in vertex_props):
            raise PlyError(f"{path}: unsupported vertex properties for a binary mesh")
        offset = n_vertices * sum(np.dtype(_TYPES[p[0]]).itemsize for p in vertex_props)
        order = "<" if fmt == "binary_little_endian" else ">"
        record = np.dtype([("n", order + _TYPES[count_type]), ("i", order + _TYPES[index_type], (3,))])
        if len(body) < offset + n_faces * record.itemsize:
            raise PlyError(f"{path}: truncated face data (only triangles are supported)")
        faces_raw: Any = np.frombuffer(body, dtype=record, count=n_faces, offset=offset)
        sizes, faces = faces_raw["n"].astype(np.int64), faces_raw["i"].astype(np.int64)
    if (sizes != 3).any():
        raise PlyError(f"{path}: face {int(np.flatnonzero(sizes != 3)[0])} is not a triangle")
    if n_faces and (faces.min() < 0 or faces.max() >= n_vertices):
        raise PlyError(f"{path}: face indices outside 0..{n_vertices - 1}")
    return vertices, np.ascontiguousarray(faces)


def _elements(path: Path, header: list[str]) -> list[tuple[str, int, list[list[str]]]]:
    """(name, count, [words after 'property']) of each element of the header's lines."""
    elements: list[tuple[str, int, list[list[str]]]] = []
    for line in header:
        words = line.split()
        if words[:1] == ["element"]:
            if len(words) != 3 or not words[2].isdigit():
                raise PlyError(f"{path}: bad element line {line.strip()!r}")
            elements.append((words[1], int(words[2]), []))
        elif words[:1] == ["property"] and elements:
            elements[-1][2].append(words[1:])
    return elements


def _ascii_faces(path: Path, body: bytes, n_vertices: int, n_faces: int) -> tuple[NDArray[Any], NDArray[Any]]:
    """(list sizes (F,), indices (F, 3)) of the ``n_faces`` lines after the vertex lines."""
    lines = body.split(b"\n", n_vertices + n_faces)[n_vertices : n_vertices + n_faces]
    if len([line for line in lines if line.strip()]) < n_faces:  # loadtxt would warn on the missing lines
        raise PlyError(f"{path}: header declares {n_faces} faces but the file has fewer lines")
    try:
        table = np.loadtxt(lines, dtype=np.int64, ndmin=2) if n_faces else np.zeros((0, 4), np.int64)
    except ValueError as exc:
        raise PlyError(f"{path}: malformed face data (only triangles are supported): {exc}") from None
    if table.shape != (n_faces, 4):
        raise PlyError(f"{path}: expected {n_faces} triangles (4 numbers a line), got {table.shape}")
    return table[:, 0], table[:, 1:]


def write_ply_mesh(target: PlyTarget, vertices: ArrayLike, faces: ArrayLike, *, comment: str = "") -> None:
    """Write a triangle mesh as binary little-endian PLY, to a path or a binary stream: float32 x y z per vertex,
    then ``vertex_indices`` lists (uchar count, int32 indices) per face, the layout :func:`read_ply_mesh` reads.
    ValueError (before writing anything) on wrong shapes, NaN/inf vertices or face indices outside the vertices."""
    verts = _float_array(vertices, "vertices", (-1, 3))
    tri = np.asarray(faces)
    if tri.ndim != 2 or tri.shape[1] != 3 or not np.issubdtype(tri.dtype, np.integer):
        raise ValueError(f"faces must be an integer (F, 3) array, got {tri.dtype} of shape {tri.shape}")
    if len(tri) and (tri.min() < 0 or tri.max() >= len(verts)):
        raise ValueError(f"faces must index the {len(verts)} vertices")
    record = np.dtype([("n", "u1"), ("i", "<i4", (3,))])
    table = np.empty(len(tri), dtype=record)
    table["n"] = 3
    table["i"] = tri
    header = _preamble("binary_little_endian", comment)
    header += [f"element vertex {len(verts)}", "property float x", "property float y", "property float z"]
    header += [f"element face {len(tri)}", "property list uchar int vertex_indices"]
    _write_ply(target, header, verts.astype("<f4").tobytes(), table.tobytes())


def _group(path: Path, columns: dict[str, NDArray[np.float64]], names: tuple[str, ...], what: str) -> Any:
    present = [name for name in names if name in columns]
    if not present:
        return None
    missing = [name for name in names if name not in columns]
    if missing:
        raise PlyError(
            f"{path}: {what} properties are partly present: has {' '.join(present)}, missing {' '.join(missing)}"
        )
    values = np.stack([columns[name] for name in names], axis=1)
    _check_finite(path, values, " ".join(names))
    return values


def _check_finite(path: Path, values: NDArray[np.float64], what: str) -> None:
    bad = ~np.isfinite(values).all(axis=tuple(range(1, values.ndim)))  # per vertex; also for no vertices
    if bad.any():
        raise PlyError(f"{path}: {what} contains NaN or inf at vertex {int(np.flatnonzero(bad)[0])}")


def _covariance_problem(cov: NDArray[np.float64], *, tolerance: float) -> str:
    """'' if every (3, 3) matrix is symmetric PSD (eigenvalues >= -tolerance * largest |entry|), else why not."""
    if not len(cov):
        return ""
    scale = np.abs(cov).reshape(len(cov), -1).max(axis=1)
    asym = np.abs(cov - cov.transpose(0, 2, 1)).reshape(len(cov), -1).max(axis=1)
    bad = asym > 1e-9 * np.maximum(scale, np.finfo(np.float64).tiny)
    if bad.any():
        return f"are not symmetric at vertex {int(np.flatnonzero(bad)[0])}"
    lowest = np.linalg.eigvalsh(cov)[:, 0]
    bad = lowest < -tolerance * scale
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        return (
            f"are not positive semi-definite at {int(bad.sum())} vertex(es), first at vertex {i} "
            f"(smallest eigenvalue {lowest[i]:.3g} m^2)"
        )
    return ""


def _float_array(values: ArrayLike, name: str, shape: tuple[int, ...]) -> NDArray[np.float64]:
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric: {exc}") from None
    expected = tuple(array.shape[0] if d == -1 and i == 0 and array.ndim else d for i, d in enumerate(shape))
    if array.shape != expected:
        raise ValueError(f"{name} must have shape {expected}, got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or inf")
    return array
