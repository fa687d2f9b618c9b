"""Bone and implant surface models on disk: STL, PLY, OBJ, OFF in; PLY, VTK, STL, OBJ out.

:func:`load_mesh` reads a file with trimesh, cleans it and validates it into a
:class:`recon.SurfaceMesh` (vertices in mm). Cleaning, in this order:

1. exact duplicate vertices are merged (an STL stores every triangle's corners
   separately, so nothing is shared until this is done); the first occurrence
   keeps its place, so files without duplicates keep their vertex order;
2. degenerate faces (a vertex used twice) are dropped;
3. duplicate faces are dropped: faces over the same three vertices with the
   same winding collapse to one, and a pair wound oppositely (a zero-volume
   "fin", two sides of one triangle) cancels and both are removed;
4. inconsistent winding (an edge walked in the same direction by its two
   faces) is repaired with trimesh;
5. a closed surface with negative signed volume (wound inward, as the
   JointTrack implant STLs are) has its faces flipped so normals point out.

What was done is recorded in a :class:`MeshRepairs` (see
:func:`load_mesh_with_repairs`) and logged at INFO level.

Every failure is a :class:`ModelFileError` whose message starts with the file
path and says what is wrong: missing or unreadable file, unknown format,
unparsable or truncated file, no faces, non-finite coordinates, an open
surface where a closed one is required (with the number of open edges), or a
size that usually means wrong units.
"""

from __future__ import annotations

import io
import logging
import os
import struct
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from recon.mesh import MeshError, SurfaceMesh

__all__ = [
    "ModelFileError", "MeshRepairs", "load_mesh", "load_mesh_with_repairs", "save_mesh",
    "read_vertex_scalars", "mesh_info", "clean_faces", "MESH_READ_SUFFIXES", "MESH_WRITE_SUFFIXES",
    "SIZE_LIMITS_MM",
]

logger = logging.getLogger(__name__)

#: Suffixes :func:`load_mesh` reads (trimesh file types).
MESH_READ_SUFFIXES = (".stl", ".ply", ".obj", ".off")
#: Suffixes :func:`save_mesh` writes. Only PLY and VTK carry per-vertex scalars.
MESH_WRITE_SUFFIXES = (".ply", ".vtk", ".stl", ".obj")
#: Plausible bounding-box diagonal (mm) of a bone or implant model; outside it the units are probably wrong.
SIZE_LIMITS_MM = (5.0, 1000.0)
_KINDS = ("bone", "implant", "other")


class ModelFileError(ValueError):
    """A model file that cannot be read or used; the message names the file and the problem."""


@dataclass(frozen=True)
class MeshRepairs:
    """What :func:`load_mesh` changed while cleaning a file (counts are numbers of items removed)."""

    merged_vertices: int = 0          # duplicate vertices merged into an earlier one
    degenerate_faces: int = 0         # faces that used one vertex twice
    duplicate_faces: int = 0          # faces removed as duplicates (same winding) or cancelling pairs
    winding_fixed: bool = False       # inconsistent face winding was made consistent
    flipped: bool = False             # a closed surface wound inward was flipped to face outward

    def as_dict(self) -> dict:
        return asdict(self)


# ----------------------------------------------------------------------------------------------------------------------
# Face and vertex cleaning (pure array functions; sessions.population uses clean_faces too)

def _row_ids(rows: np.ndarray) -> np.ndarray:
    """One hashable 1-D key per row of a small non-negative int64 array (fast np.unique on rows)."""
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    top = int(rows.max()) + 1 if rows.size else 1
    if top ** rows.shape[1] < 2**62:
        key = np.zeros(len(rows), dtype=np.int64)
        for j in range(rows.shape[1]):
            key = key * top + rows[:, j]
        return key
    return rows.view(np.dtype((np.void, 8 * rows.shape[1]))).reshape(-1)


def _merge_vertices(vertices: np.ndarray, faces: np.ndarray, decimals: int = 6):
    """Merge vertices equal to ``decimals`` decimal places of a mm; first occurrences keep their order."""
    key = np.ascontiguousarray(np.round(vertices * 10.0**decimals).astype(np.int64))
    key = key.view(np.dtype((np.void, 24))).reshape(-1)
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    if len(first) == len(vertices):
        return vertices, faces, 0
    order = np.argsort(first)  # unique groups in order of first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return vertices[first[order]], rank[inverse][faces], len(vertices) - len(first)


def clean_faces(faces) -> tuple[np.ndarray, int, int]:
    """Drop degenerate and duplicate faces; returns ``(faces, n_degenerate, n_duplicate_removed)``.

    Faces over the same three vertices are grouped and their windings counted
    (+1 for one cyclic order, -1 for the other). A group with net winding 0
    (e.g. a triangle and its reverse: a zero-volume fin) is removed entirely;
    otherwise one face with the majority winding is kept. This keeps every
    edge's directed-use count consistent, so a closed surface stays closed.
    The order of the kept faces is preserved.
    """
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    degenerate = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    f = f[~degenerate]
    if len(f) == 0:
        return f.astype(np.int32), int(degenerate.sum()), 0
    # winding parity: rotate each face so its smallest index comes first, then compare the other two
    start = np.argmin(f, axis=1)
    rows = np.arange(len(f))
    second = f[rows, (start + 1) % 3]
    third = f[rows, (start + 2) % 3]
    sign = np.where(second < third, 1, -1)
    _, inverse, counts = np.unique(_row_ids(np.sort(f, axis=1)), return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    if np.all(counts == 1):
        return f.astype(np.int32), int(degenerate.sum()), 0
    net = np.zeros(len(counts), dtype=np.int64)
    np.add.at(net, inverse, sign)
    # keep the first face of each group whose winding agrees with the group's net winding
    candidates = np.flatnonzero((net[inverse] != 0) & (np.sign(net[inverse]) == sign))
    _, first = np.unique(inverse[candidates], return_index=True)
    keep = np.zeros(len(f), dtype=bool)
    keep[candidates[first]] = True
    return f[keep].astype(np.int32), int(degenerate.sum()), int(len(f) - keep.sum())


def _winding_consistent(faces: np.ndarray) -> bool:
    """True if no directed edge is used twice (neighbouring faces are wound the same way)."""
    f = faces.astype(np.int64)
    half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return len(np.unique(_row_ids(half))) == len(half)


def _clean(vertices, faces, *, orient: bool = True):
    vertices, faces, merged = _merge_vertices(vertices, faces)
    faces, degenerate, duplicate = clean_faces(faces)
    winding_fixed = False
    if len(faces) and not _winding_consistent(faces):
        import trimesh

        tm = trimesh.Trimesh(vertices, faces, process=False)
        trimesh.repair.fix_winding(tm)
        if not np.array_equal(tm.faces, faces):
            faces = np.asarray(tm.faces, dtype=np.int32)
            winding_fixed = True
    return vertices, faces, MeshRepairs(merged, degenerate, duplicate, winding_fixed, False)


# ----------------------------------------------------------------------------------------------------------------------
# Reading

def _fail(path, problem: str) -> ModelFileError:
    return ModelFileError(f"{path}: {problem}")


def _check_stl_bytes(path: Path, data: bytes) -> None:
    """Binary STL must be 84 + 50 n bytes; anything else must be ASCII STL (``solid`` ... ``facet``)."""
    if len(data) >= 84:
        (n,) = struct.unpack("<I", data[80:84])
        expected = 84 + 50 * n
        if len(data) == expected:
            return
    else:
        n = expected = None
    head = data[:1024].lstrip()
    if head[:5].lower() == b"solid" and (b"facet" in data[:4096].lower() or b"endsolid" in data[-512:].lower()):
        try:
            data[:4096].decode("ascii")
            return
        except UnicodeDecodeError:
            pass
    if n is None:
        raise _fail(path, f"not a valid STL file: {len(data)} bytes is too short for a binary STL (84-byte header) "
                          "and it is not ASCII STL")
    if len(data) < expected and n <= 50_000_000 and _plausible_binary_stl(data):
        raise _fail(path, f"truncated binary STL: the header declares {n} triangles ({expected} bytes) but the file "
                          f"has only {len(data)} bytes (an interrupted copy or download?)")
    raise _fail(path, f"not a valid STL file: not ASCII STL, and as binary STL its header declares {n} triangles "
                      f"({expected} bytes) but the file has {len(data)} bytes")


def _plausible_binary_stl(data: bytes) -> bool:
    """The complete triangle records present hold finite coordinates of sane size (not random bytes)."""
    n_complete = min((len(data) - 84) // 50, 1000)
    if n_complete == 0:
        return True
    table = np.frombuffer(data, dtype=[("normal", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")],
                          count=n_complete, offset=84)
    v = table["v"]
    return bool(np.all(np.isfinite(v)) and np.all(np.abs(v) < 1e7))


def _read_arrays(path: Path) -> tuple[np.ndarray, np.ndarray]:
    suffix = path.suffix.lower()
    if not path.exists():
        raise _fail(path, "no such file")
    if path.is_dir():
        raise _fail(path, "is a directory, not a mesh file")
    if suffix not in MESH_READ_SUFFIXES:
        raise _fail(path, f"not a mesh format fluorokin reads (suffix {path.suffix or '(none)'!r}; "
                          f"expected one of {', '.join(MESH_READ_SUFFIXES)})")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise _fail(path, f"cannot be read ({exc.strerror or exc})") from exc
    if len(data) == 0:
        raise _fail(path, "the file is empty (0 bytes)")
    if suffix == ".stl":
        _check_stl_bytes(path, data)
    import trimesh

    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=suffix[1:], process=False, force="mesh")
    except Exception as exc:  # trimesh raises many types for malformed files
        raise _fail(path, f"could not be parsed as {suffix[1:].upper()} ({type(exc).__name__}: {exc})") from exc
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    return vertices, faces


def load_mesh_with_repairs(path, *, require_closed: bool = False, kind: str = "bone",
                           name: str | None = None) -> tuple[SurfaceMesh, MeshRepairs]:
    """Like :func:`load_mesh`, also returning the :class:`MeshRepairs` record of what cleaning changed."""
    path = Path(path)
    if kind not in _KINDS:
        raise ValueError(f"kind must be one of {_KINDS}, got {kind!r}")
    vertices, faces = _read_arrays(path)
    if len(faces) == 0:
        raise _fail(path, f"the file contains no faces ({len(vertices)} vertices): an empty or unparsable "
                          f"{path.suffix[1:].upper()} file")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise _fail(path, f"a face refers to vertex {int(faces.max())} but there are {len(vertices)} vertices")
    bad = ~np.all(np.isfinite(vertices), axis=1)
    if bad.any():
        raise _fail(path, f"{int(bad.sum())} of {len(vertices)} vertices have non-finite (NaN or infinite) "
                          f"coordinates, e.g. vertex {int(np.flatnonzero(bad)[0])}")
    vertices, faces, repairs = _clean(vertices, faces)
    if len(faces) == 0:
        raise _fail(path, "every face is degenerate or duplicated: nothing is left")
    try:
        mesh = SurfaceMesh(vertices, faces, name=name if name is not None else path.stem)
    except MeshError as exc:
        raise _fail(path, str(exc)) from exc

    if kind in ("bone", "implant"):
        diagonal = mesh.extent_mm
        lo, hi = SIZE_LIMITS_MM
        if not lo <= diagonal <= hi:
            side = f"over {hi:g} mm" if diagonal > hi else f"under {lo:g} mm"
            hint = " (a model in metres?)" if diagonal < lo else ""
            raise _fail(path, f"a {kind} model whose bounding-box diagonal is {diagonal:.4g} mm ({side}) usually "
                              f"means wrong units (expected mm){hint}")
    if mesh.is_closed and mesh.volume_mm3 < 0:
        mesh = SurfaceMesh(mesh.vertices, mesh.faces[:, ::-1], name=mesh.name)
        repairs = MeshRepairs(**{**repairs.as_dict(), "flipped": True})
    if require_closed and not mesh.is_closed:
        raise _fail(path, f"the surface is not closed: {mesh.n_open_edges} open edges (edges not shared by exactly "
                          "two faces); a closed surface is needed for masks and thickness images")
    if repairs != MeshRepairs():
        logger.info("%s: cleaned on load: %s", path, repairs)
    return mesh, repairs


def load_mesh(path, *, require_closed: bool = False, kind: str = "bone", name: str | None = None) -> SurfaceMesh:
    """Read an STL/PLY/OBJ/OFF file (mm) into a clean :class:`recon.SurfaceMesh`.

    Parameters
    ----------
    path : path-like
        The model file; the suffix chooses the format.
    require_closed : bool
        Raise unless the surface is closed (every edge shared by exactly two
        faces), as masks and thickness images need.
    kind : {"bone", "implant", "other"}
        Bones and implants must have a bounding-box diagonal within
        :data:`SIZE_LIMITS_MM` (5-1000 mm); "other" skips the size check.
    name : str, optional
        The mesh name; defaults to the file stem.

    Raises
    ------
    ModelFileError
        With the file path and the problem in the message.
    """
    return load_mesh_with_repairs(path, require_closed=require_closed, kind=kind, name=name)[0]


def read_vertex_scalars(path) -> dict[str, np.ndarray]:
    """Per-vertex scalar properties of a PLY file other than x, y, z (e.g. written by :func:`save_mesh`).

    The arrays follow the file's vertex order, which :func:`load_mesh` keeps
    whenever the file has no duplicate vertices (true for files written here).
    """
    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise _fail(path, "per-vertex scalars are read from PLY files only")
    header, body_start, fmt = _ply_header(path)
    vertex_props = header.get("vertex")
    if vertex_props is None:
        raise _fail(path, "the PLY file has no vertex element")
    count, props = vertex_props
    if any(t == "list" or t not in _PLY_TYPES for _, t in props):
        raise _fail(path, "list or unknown property types on PLY vertices are not supported")
    if list(header)[0] != "vertex":
        raise _fail(path, "the vertex element must come first in the PLY file to read its scalars")
    if fmt == "ascii":
        with open(path, "rb") as fh:
            fh.seek(body_start)
            lines = [fh.readline() for _ in range(count)]
        try:
            table = np.loadtxt(lines, ndmin=2, dtype=np.float64)
        except ValueError as exc:
            raise _fail(path, f"could not read the ASCII PLY vertex records ({exc})") from exc
        if table.shape != (count, len(props)):
            raise _fail(path, f"expected {count} vertex records of {len(props)} values, got {table.shape}")
        return {p: table[:, j].astype(_PLY_TYPES[t]) for j, (p, t) in enumerate(props) if p not in ("x", "y", "z")}
    endian = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(p, endian + _PLY_TYPES[t]) for p, t in props])
    with open(path, "rb") as fh:
        fh.seek(body_start)
        raw = fh.read(count * dtype.itemsize)
    if len(raw) < count * dtype.itemsize:
        raise _fail(path, "truncated PLY file: fewer vertex records than the header declares")
    table = np.frombuffer(raw, dtype=dtype, count=count)
    return {p: table[p].astype(table[p].dtype.newbyteorder("=")) for p, _ in props if p not in ("x", "y", "z")}


_PLY_TYPES = {
    "char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
    "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
    "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8",
}


def _ply_header(path: Path):
    """Parse a PLY header: ({element: (count, [(prop, type)])}, byte offset of the body, format)."""
    with open(path, "rb") as fh:
        head = fh.read(65536)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise _fail(path, "not a PLY file (no 'ply' magic or no end_header)")
    nl = head.find(b"\n", end)
    body_start = nl + 1 if nl >= 0 else len(head)
    elements, current, fmt = {}, None, None
    for line in head[:end].decode("ascii", "replace").splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format":
            fmt = parts[1]
        elif parts[0] == "element":
            current = parts[1]
            elements[current] = (int(parts[2]), [])
        elif parts[0] == "property" and current is not None:
            if parts[1] == "list":
                elements[current][1].append((parts[-1], "list"))
            else:
                elements[current][1].append((parts[2], parts[1]))
    return elements, body_start, fmt


# ----------------------------------------------------------------------------------------------------------------------
# Writing

_PLY_NAMES = {"f8": "double", "f4": "float", "i4": "int", "u4": "uint", "i2": "short", "u2": "ushort",
              "i1": "char", "u1": "uchar"}


def _scalar_arrays(mesh: SurfaceMesh, vertex_scalars) -> dict[str, np.ndarray]:
    out = {}
    for key, values in (vertex_scalars or {}).items():
        key = str(key)
        if not key or any(c.isspace() for c in key) or key in ("x", "y", "z"):
            raise ValueError(f"vertex scalar name {key!r} must be non-empty, without spaces, and not x/y/z")
        a = np.asarray(values)
        if a.dtype == bool:
            a = a.astype(np.uint8)
        if a.dtype.kind not in "fiu":
            raise ValueError(f"vertex scalar {key!r} must be numeric, got dtype {a.dtype}")
        if a.dtype.kind == "f" and a.dtype.itemsize not in (4, 8):
            a = a.astype(np.float64)
        if a.dtype.kind in "iu" and a.dtype.itemsize == 8:
            a = a.astype(np.int32 if a.dtype.kind == "i" else np.uint32)
        if a.shape != (mesh.n_vertices,):
            raise ValueError(f"vertex scalar {key!r} must have shape ({mesh.n_vertices},), got {a.shape}")
        out[key] = a
    return out


def _ply_bytes(mesh: SurfaceMesh, scalars: dict[str, np.ndarray]) -> bytes:
    vdtype = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")] + [(k, "<" + a.dtype.str[1:]) for k, a in scalars.items()]
    table = np.empty(mesh.n_vertices, dtype=vdtype)
    for i, axis in enumerate("xyz"):
        table[axis] = mesh.vertices[:, i]
    for k, a in scalars.items():
        table[k] = a
    ftable = np.empty(mesh.n_faces, dtype=[("n", "u1"), ("v", "<i4", (3,))])
    ftable["n"] = 3
    ftable["v"] = mesh.faces
    lines = ["ply", "format binary_little_endian 1.0", "comment written by fluorokin (units: mm)",
             f"element vertex {mesh.n_vertices}"]
    lines += [f"property {_PLY_NAMES[np.dtype(t).str[1:]]} {name}" for name, t in vdtype]
    lines += [f"element face {mesh.n_faces}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(lines) + "\n").encode("ascii") + table.tobytes() + ftable.tobytes()


def _vtk_bytes(mesh: SurfaceMesh, scalars: dict[str, np.ndarray]) -> bytes:
    buf = io.StringIO()
    buf.write(f"# vtk DataFile Version 3.0\n{mesh.name} (fluorokin, mm)\nASCII\nDATASET POLYDATA\n")
    buf.write(f"POINTS {mesh.n_vertices} double\n")
    np.savetxt(buf, mesh.vertices, fmt="%.17g")
    buf.write(f"POLYGONS {mesh.n_faces} {4 * mesh.n_faces}\n")
    np.savetxt(buf, np.column_stack([np.full(mesh.n_faces, 3), mesh.faces]), fmt="%d")
    if scalars:
        buf.write(f"POINT_DATA {mesh.n_vertices}\n")
        for key, a in scalars.items():
            vtk_type = "double" if a.dtype.kind == "f" else "int"
            buf.write(f"SCALARS {key} {vtk_type} 1\nLOOKUP_TABLE default\n")
            np.savetxt(buf, a.reshape(-1, 1), fmt="%.17g" if a.dtype.kind == "f" else "%d")
    return buf.getvalue().encode("ascii")


def _obj_bytes(mesh: SurfaceMesh) -> bytes:
    buf = io.StringIO()
    buf.write(f"# {mesh.name}, written by fluorokin (units: mm)\n")
    np.savetxt(buf, mesh.vertices, fmt="v %.17g %.17g %.17g")
    np.savetxt(buf, mesh.faces + 1, fmt="f %d %d %d")
    return buf.getvalue().encode("ascii")


def _stl_bytes(mesh: SurfaceMesh) -> bytes:
    table = np.zeros(mesh.n_faces, dtype=[("normal", "<f4", (3,)), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    table["normal"] = mesh.face_normals
    table["v"] = mesh.vertices[mesh.faces]
    header = f"fluorokin {mesh.name} (mm)".encode("ascii", "replace")[:80].ljust(80, b" ")
    return header + struct.pack("<I", mesh.n_faces) + table.tobytes()


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_mesh(path, mesh: SurfaceMesh, vertex_scalars: dict[str, np.ndarray] | None = None) -> Path:
    """Write ``mesh`` (mm) to ``path``, the format chosen by the suffix.

    * ``.ply``: binary little-endian, double coordinates, and one vertex
      property per entry of ``vertex_scalars`` (name -> (N,) numeric array,
      e.g. surface distance in mm); read them back with :func:`read_vertex_scalars`.
    * ``.vtk``: legacy ASCII POLYDATA with POINT_DATA scalars (ParaView, pyvista).
    * ``.stl`` (binary, float32) and ``.obj``: geometry only; passing scalars is an error.

    The file is written to a temporary name and renamed, so it is never half-written.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_WRITE_SUFFIXES:
        raise ValueError(f"{path}: cannot write {path.suffix or 'files without a suffix'!r}; "
                         f"expected one of {', '.join(MESH_WRITE_SUFFIXES)}")
    scalars = _scalar_arrays(mesh, vertex_scalars)
    if scalars and suffix in (".stl", ".obj"):
        raise ValueError(f"{path}: {suffix} files cannot hold per-vertex scalars; write .ply or .vtk")
    if suffix == ".ply":
        data = _ply_bytes(mesh, scalars)
    elif suffix == ".vtk":
        data = _vtk_bytes(mesh, scalars)
    elif suffix == ".obj":
        data = _obj_bytes(mesh)
    else:
        data = _stl_bytes(mesh)
    _atomic_write(path, data)
    return path


# ----------------------------------------------------------------------------------------------------------------------
# Information

def _units_guess(diagonal_mm: float) -> str:
    lo, hi = SIZE_LIMITS_MM
    if lo <= diagonal_mm <= hi:
        return "mm"
    if diagonal_mm < lo:
        return "m? (too small for mm: a knee model in metres would need x1000)"
    return "unknown (too large for a knee model in mm)"


def mesh_info(path) -> dict:
    """A summary of a model file for ``fluorokin info`` (raises :class:`ModelFileError` if unreadable).

    Keys: ``path``, ``format``, ``name``, ``vertices``, ``faces``, ``closed``,
    ``open_edges``, ``volume_mm3`` (signed, after orienting), ``bounding_box_mm``
    ([[xmin, ymin, zmin], [xmax, ymax, zmax]]), ``size_mm`` (box edge lengths),
    ``diagonal_mm``, ``units_guess``, ``repairs`` (what loading cleaned).
    No size check is applied, so files in the wrong units are still described.
    """
    path = Path(path)
    mesh, repairs = load_mesh_with_repairs(path, kind="other")
    box = mesh.bounding_box_mm
    return {
        "path": str(path),
        "format": path.suffix[1:].upper(),
        "name": mesh.name,
        "vertices": mesh.n_vertices,
        "faces": mesh.n_faces,
        "closed": mesh.is_closed,
        "open_edges": mesh.n_open_edges,
        "volume_mm3": mesh.volume_mm3,
        "bounding_box_mm": box.tolist(),
        "size_mm": (box[1] - box[0]).tolist(),
        "diagonal_mm": mesh.extent_mm,
        "units_guess": _units_guess(mesh.extent_mm),
        "repairs": repairs.as_dict(),
    }
