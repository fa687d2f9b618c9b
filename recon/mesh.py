"""Triangle surface meshes as plain arrays, with the topology the renderers need.

:class:`SurfaceMesh` is deliberately small: vertices (mm, model frame), faces
(counter-clockwise seen from outside, so normals point out), and cached edge
topology. Reading files is :mod:`sessions.models`' job.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

__all__ = ["SurfaceMesh", "MeshError"]


class MeshError(ValueError):
    """A mesh that cannot be used for what was asked (empty, open, absurd size)."""


@dataclass(frozen=True, eq=False)
class SurfaceMesh:
    """A triangle mesh. ``vertices`` (N, 3) float64 mm; ``faces`` (F, 3) int32."""

    vertices: np.ndarray
    faces: np.ndarray
    name: str = "mesh"

    def __post_init__(self):
        v = np.ascontiguousarray(self.vertices, dtype=np.float64)
        f = np.ascontiguousarray(self.faces, dtype=np.int32)
        if v.ndim != 2 or v.shape[1] != 3:
            raise MeshError(f"{self.name}: vertices must have shape (N, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise MeshError(f"{self.name}: faces must have shape (F, 3), got {f.shape}")
        if len(v) == 0 or len(f) == 0:
            raise MeshError(f"{self.name}: the mesh is empty ({len(v)} vertices, {len(f)} faces)")
        if f.min() < 0 or f.max() >= len(v):
            raise MeshError(f"{self.name}: a face refers to a vertex that does not exist")
        if not np.all(np.isfinite(v)):
            raise MeshError(f"{self.name}: vertex coordinates must be finite")
        v.setflags(write=False)
        f.setflags(write=False)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    @cached_property
    def face_normals(self) -> np.ndarray:
        """Unit outward normals (F, 3) in the model frame."""
        a, b, c = (self.vertices[self.faces[:, i]] for i in range(3))
        n = np.cross(b - a, c - a)
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.where(length > 0, length, 1.0)

    @cached_property
    def face_centroids(self) -> np.ndarray:
        return self.vertices[self.faces].mean(axis=1)

    @cached_property
    def _edge_topology(self):
        f = self.faces.astype(np.int64)
        half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # (3F, 2) directed
        face_of_half = np.tile(np.arange(len(f)), 3)
        key = np.sort(half, axis=1)
        order = np.lexsort((key[:, 1], key[:, 0]))
        key, face_of_half = key[order], face_of_half[order]
        new = np.ones(len(key), dtype=bool)
        new[1:] = np.any(key[1:] != key[:-1], axis=1)
        starts = np.flatnonzero(new)
        counts = np.diff(np.append(starts, len(key)))
        edges = key[starts]
        edge_faces = np.full((len(edges), 2), -1, dtype=np.int64)
        edge_faces[:, 0] = face_of_half[starts]
        two = counts >= 2
        edge_faces[two, 1] = face_of_half[starts[two] + 1]
        return edges.astype(np.int32), edge_faces.astype(np.int32), counts

    @property
    def edges(self) -> np.ndarray:
        """Unique undirected edges (E, 2) as vertex index pairs."""
        return self._edge_topology[0]

    @property
    def edge_faces(self) -> np.ndarray:
        """The two faces (E, 2) beside each edge; -1 where an edge has only one."""
        return self._edge_topology[1]

    @property
    def is_closed(self) -> bool:
        """Every edge is shared by exactly two faces (a watertight 2-manifold surface)."""
        return bool(np.all(self._edge_topology[2] == 2))

    @property
    def n_open_edges(self) -> int:
        return int(np.sum(self._edge_topology[2] != 2))

    @property
    def bounding_box_mm(self) -> np.ndarray:
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def extent_mm(self) -> float:
        """Length of the bounding-box diagonal (mm)."""
        lo, hi = self.bounding_box_mm
        return float(np.linalg.norm(hi - lo))

    @cached_property
    def volume_mm3(self) -> float:
        """Signed volume by the divergence theorem (positive for outward normals)."""
        a, b, c = (self.vertices[self.faces[:, i]] for i in range(3))
        return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)

    def require_closed(self) -> "SurfaceMesh":
        if not self.is_closed:
            raise MeshError(
                f"{self.name}: the surface is not closed ({self.n_open_edges} edges are not shared by exactly "
                "two faces); a closed surface is needed for masks and thickness"
            )
        return self

    def transformed(self, matrix) -> "SurfaceMesh":
        """A copy with vertices mapped by a 4x4 transform."""
        m = np.asarray(matrix, dtype=float)
        return SurfaceMesh(self.vertices @ m[:3, :3].T + m[:3, 3], self.faces, name=self.name)

    def with_vertices(self, vertices) -> "SurfaceMesh":
        """Same connectivity, new vertex positions (shape models keep the topology)."""
        mesh = SurfaceMesh(vertices, self.faces, name=self.name)
        if mesh.n_vertices != self.n_vertices:
            raise MeshError(f"{self.name}: expected {self.n_vertices} vertices, got {mesh.n_vertices}")
        if "_edge_topology" in self.__dict__:  # topology depends on faces only: share it
            mesh.__dict__["_edge_topology"] = self.__dict__["_edge_topology"]
        return mesh
