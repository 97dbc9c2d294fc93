"""Connected components of a graph given as pairs of linked nodes, by union-find in numpy (the charts of a map,
the regions of a mesh)."""

from __future__ import annotations

import numpy as np


def component_labels(count: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(count,) int64 the component of each of ``count`` nodes, numbered from 0 in the order of their smallest
    node, where node ``a[k]`` is linked to node ``b[k]``. Each round hooks the larger root of every link that
    still joins two trees under the smaller one, then flattens the trees."""
    parent = np.arange(count)
    a, b = np.asarray(a, np.intp), np.asarray(b, np.intp)
    while len(a):
        parent = _roots(parent)
        ra, rb = parent[a], parent[b]
        apart = ra != rb
        a, b, ra, rb = a[apart], b[apart], ra[apart], rb[apart]
        np.minimum.at(parent, np.maximum(ra, rb), np.minimum(ra, rb))
    return np.unique(_roots(parent), return_inverse=True)[1].reshape(count)


def _roots(parent: np.ndarray) -> np.ndarray:
    """Every node's root in the forest ``parent`` (each node's parent, roots their own), by pointer jumping."""
    while True:
        up = parent[parent]
        if np.array_equal(up, parent):
            return parent
        parent = up
