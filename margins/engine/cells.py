"""A structure is the union of its labelled voxel cells: exact signed distance at the cell centres.

Each voxel is a closed box (the cell) around its centre, spacing h_a wide along axis a. At every
cell centre c the signed distance to the boundary of the union U of labelled cells is

    outside (c not labelled):  + min over labelled cells j of  |c - box_j|
    inside  (c labelled):      - min over unlabelled cells j of |c - box_j|

with |c - box_j|^2 = sum_a ((|i_a - j_a| - 1/2)_+ h_a)^2 (i the index of c), exactly: a face
neighbour is h/2 away, an edge neighbour h/sqrt(2), a corner neighbour h sqrt(3)/2 (the old EDT between centres minus h/2 was
h/2 for face neighbours too, but cut inside the cells at their edges and corners).

The squared distance is a sum of per-axis terms, so it is computed by three 1-D passes (min-plus
transforms, as for the Euclidean distance transform). Along one line the term for |i - j| >= 1 is
h^2 (|i - j| - 1/2)^2: a parabola centred on the face between j and its neighbour towards i. So one
pass is the lower envelope of parabolas at the half-integer faces m + 1/2 with value
min(g(m), g(m + 1)) (Felzenszwalb and Huttenlocher's algorithm, linear per line), and the cell's
own value g(i). Applying a face parabola also on its far side only adds values that are never
smaller than the true term, so the minimum is exact.

Cells beyond the crop are never sites: the crop pads the structure by two voxels on every side
that is not an image face, and across an image face the structure touches it is extruded, where a
beyond-face cell is never nearer than its in-crop copy on the face.
"""

from __future__ import annotations

import numpy as np

try:
    import numba as nb
except ImportError:  # pragma: no cover
    nb = None  # type: ignore[assignment]

INF = np.inf


def _line_envelope(g, out, h2, vpos, vval, z):
    """out[i] = min(g[i], min_m G(m) + h2 (i - m - 1/2)^2), G(m) = min(g[m], g[m+1]), for one line."""
    n = g.shape[0]
    k = -1
    for m in range(-1, n):
        a = g[m] if m >= 0 else INF
        b = g[m + 1] if m + 1 < n else INF
        val = a if a < b else b
        if val == INF:
            continue
        pos = m + 0.5
        if k < 0:
            k = 0
            vpos[0] = pos
            vval[0] = val
            z[0] = -INF
            z[1] = INF
            continue
        s = ((val / h2 + pos * pos) - (vval[k] / h2 + vpos[k] * vpos[k])) / (2.0 * (pos - vpos[k]))
        while s <= z[k]:
            k -= 1
            s = ((val / h2 + pos * pos) - (vval[k] / h2 + vpos[k] * vpos[k])) / (2.0 * (pos - vpos[k]))
        k += 1
        vpos[k] = pos
        vval[k] = val
        z[k] = s
        z[k + 1] = INF
    if k < 0:
        for i in range(n):
            out[i] = g[i]
        return
    j = 0
    for i in range(n):
        while z[j + 1] < i:
            j += 1
        d = i - vpos[j]
        e = vval[j] + h2 * d * d
        out[i] = g[i] if g[i] < e else e


if nb is not None:
    _line_envelope_nb = nb.njit(cache=True, inline="always")(_line_envelope)

    @nb.njit(cache=True, parallel=True, nogil=True)
    def _pass(arr, axis, h2):
        """One 1-D pass along `axis` of the (n0, n1, n2) array, in place."""
        n0, n1, n2 = arr.shape
        n = arr.shape[axis]
        others = (n1 * n2) if axis == 0 else ((n0 * n2) if axis == 1 else (n0 * n1))
        for line in nb.prange(others):
            g = np.empty(n)
            out = np.empty(n)
            vpos = np.empty(n + 1)
            vval = np.empty(n + 1)
            z = np.empty(n + 2)
            if axis == 0:
                a, b = line // n2, line % n2
                for i in range(n):
                    g[i] = arr[i, a, b]
                _line_envelope_nb(g, out, h2, vpos, vval, z)
                for i in range(n):
                    arr[i, a, b] = out[i]
            elif axis == 1:
                a, b = line // n2, line % n2
                for i in range(n):
                    g[i] = arr[a, i, b]
                _line_envelope_nb(g, out, h2, vpos, vval, z)
                for i in range(n):
                    arr[a, i, b] = out[i]
            else:
                a, b = line // n1, line % n1
                for i in range(n):
                    g[i] = arr[a, b, i]
                _line_envelope_nb(g, out, h2, vpos, vval, z)
                for i in range(n):
                    arr[a, b, i] = out[i]
else:  # pragma: no cover
    def _pass(arr, axis, h2):
        moved = np.moveaxis(arr, axis, 0)
        n = moved.shape[0]
        buf = [np.empty(n), np.empty(n + 1), np.empty(n + 1), np.empty(n + 2)]
        for idx in np.ndindex(moved.shape[1:]):
            line = moved[(slice(None),) + idx].copy()
            _line_envelope(line, buf[0], h2, buf[1], buf[2], buf[3])
            moved[(slice(None),) + idx] = buf[0]


def box_distance(sites: np.ndarray, spacing) -> np.ndarray:
    """Distance (mm) from every cell centre to the union of the closed cells where `sites` is True
    (0 on the sites themselves; inf when there is no site)."""
    d2 = np.where(np.asarray(sites, dtype=bool), 0.0, INF)
    for axis in range(3):
        _pass(d2, axis, float(spacing[axis]) ** 2)
    return np.sqrt(d2)


def signed_distance(mask: np.ndarray, spacing) -> np.ndarray:
    """Signed distance (mm) at every cell centre to the boundary of the union of labelled cells:
    positive outside, negative inside (-inf inside a crop that holds no unlabelled cell)."""
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        raise ValueError("empty structure")
    outside = box_distance(mask, spacing)
    inside = box_distance(~mask, spacing) if not mask.all() else np.full(mask.shape, INF)
    return np.where(mask, -inside, outside)


def half_diagonal(spacing) -> float:
    """Largest distance (mm) of a point of a cell from the cell's centre."""
    return 0.5 * float(np.sqrt(np.sum(np.square(spacing))))
