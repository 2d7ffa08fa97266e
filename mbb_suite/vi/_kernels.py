"""Numba kernels of the value iteration: N-D multilinear interpolation and the Bellman backup.

Both work on a flat C-ordered value array ``values`` of a regular grid with ``shape``/``strides``
(in elements). A query point is given by its *grid coordinates* ``c`` (one float per axis, node
``k`` of axis ``d`` at ``c[d] == k``), already clamped into ``[0, n_d - 1]`` on an ordinary axis and
reduced into ``[0, n_d)`` on a periodic one, where the cell ``[n_d - 1, n_d)`` joins the last node
to node 0. Keeping the grid geometry out of the kernels keeps them generic in the dimension.
"""

from __future__ import annotations

import numba
import numpy as np

MODE_MAX = 0
MODE_BOLTZMANN = 1

_OPTS = dict(cache=True, nogil=True, fastmath=False)


@numba.njit(inline="always", **_OPTS)
def _interp_one(values, shape, strides, periodic, c, idx, w):
    """Multilinear interpolation at one point; ``idx``/``w`` are scratch buffers of 2**D entries."""
    dim = shape.shape[0]
    idx[0] = 0
    w[0] = 1.0
    m = 1
    for d in range(dim):
        n = shape[d]
        x = np.float64(c[d])
        i = int(np.floor(x))
        if periodic[d]:
            f = x - i
            i = i % n
            j = i + 1
            if j == n:
                j = 0
        else:
            if i > n - 2:
                i = n - 2
            if i < 0:
                i = 0
            f = x - i
            if f < 0.0:
                f = 0.0
            elif f > 1.0:
                f = 1.0
            j = i + 1
        lo = i * strides[d]
        hi = j * strides[d]
        g = 1.0 - f
        for k in range(m):
            idx[m + k] = idx[k] + hi
            w[m + k] = w[k] * f
            idx[k] += lo
            w[k] *= g
        m *= 2
    total = 0.0
    for k in range(m):
        if w[k] != 0.0:
            total += w[k] * values[idx[k]]
    return total


@numba.njit(parallel=True, **_OPTS)
def interpolate(values, shape, strides, periodic, coords):
    """Interpolated values at ``coords`` ``(P, D)``; returns ``(P,)`` float64."""
    npts = coords.shape[0]
    corners = 1 << shape.shape[0]
    out = np.empty(npts)
    for p in numba.prange(npts):
        idx = np.empty(corners, dtype=np.int64)
        w = np.empty(corners)
        out[p] = _interp_one(values, shape, strides, periodic, coords[p], idx, w)
    return out


@numba.njit(parallel=True, **_OPTS)
def q_values(values, shape, strides, periodic, coords, terminal, discount):
    """Q ``(P, A)``: ``terminal[p, a]`` where it is not NaN, else ``discount * V(coords[p, a])``."""
    npts, nact = terminal.shape
    corners = 1 << shape.shape[0]
    out = np.empty((npts, nact))
    for p in numba.prange(npts):
        idx = np.empty(corners, dtype=np.int64)
        w = np.empty(corners)
        for a in range(nact):
            t = terminal[p, a]
            if t == t:
                out[p, a] = t
            else:
                out[p, a] = discount * _interp_one(values, shape, strides, periodic, coords[p, a], idx, w)
    return out


@numba.njit(parallel=True, **_OPTS)
def backup(values, shape, strides, periodic, coords, terminal, discount, mode, scale):
    """One Bellman backup of ``P`` states over ``A`` actions; returns the new values ``(P,)``.

    ``mode`` 0: ``max_a Q``; 1: Boltzmann ``sum_a p_a Q_a`` with ``p ∝ exp(Q / scale)``.
    """
    npts, nact = terminal.shape
    corners = 1 << shape.shape[0]
    out = np.empty(npts)
    for p in numba.prange(npts):
        idx = np.empty(corners, dtype=np.int64)
        w = np.empty(corners)
        q = np.empty(nact)
        best = -np.inf
        for a in range(nact):
            t = terminal[p, a]
            if t == t:
                qa = np.float64(t)
            else:
                qa = discount * _interp_one(values, shape, strides, periodic, coords[p, a], idx, w)
            q[a] = qa
            if qa > best:
                best = qa
        if mode == MODE_MAX:
            out[p] = best
        else:
            num = 0.0
            den = 0.0
            for a in range(nact):
                e = np.exp((q[a] - best) / scale)
                num += e * q[a]
                den += e
            out[p] = num / den
    return out
