"""Spatially coherent parts of a large triangle mesh, so that xatlas can chart each part on its own.

xatlas grows every chart one face at a time and re-fits the whole chart (basis, projection, boundary check) at each
step, and it scans all charts of a mesh for each face it adds; a mesh is charted by one task. One big mesh
(a scan of a million triangles) thus takes minutes on one core. Cut into compact parts of a bounded face count,
each added to the atlas as a mesh of its own, the parts are charted by xatlas's task threads side by side, each
in time bounded by its own size, and packed together into one map.
"""

from __future__ import annotations

import numpy as np


def spatial_parts(centroids: np.ndarray, max_faces: int) -> list[np.ndarray]:
    """Split the faces with ``centroids`` (T, 3) into ceil(T / max_faces) parts of near-equal face count, by
    halving each part at a face-count quantile along the longest side of its bounding box (a k-d tree cut).

    Returns the parts as sorted arrays of face indices; together they hold every face once."""
    count = len(centroids)
    parts = max(1, -(-count // max(1, max_faces)))
    out = []
    todo = [(np.arange(count), parts)]
    while todo:
        faces, k = todo.pop()
        if k == 1:
            out.append(np.sort(faces))
            continue
        points = centroids[faces]
        axis = int(np.argmax(points.max(axis=0) - points.min(axis=0)))
        left = k // 2
        cut = len(faces) * left // k
        order = np.argpartition(points[:, axis], cut) if 0 < cut < len(faces) else np.arange(len(faces))
        todo.append((faces[order[cut:]], k - left))
        todo.append((faces[order[:cut]], left))
    return out


def part_mesh(triangles: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The sub-mesh of ``triangles`` (T, 3) made of ``faces``: (the vertices it uses, as indices into the whole
    mesh's vertices; its triangles (len(faces), 3) as indices into those)."""
    used, local = np.unique(triangles[faces], return_inverse=True)
    return used, local.reshape(-1, 3)
