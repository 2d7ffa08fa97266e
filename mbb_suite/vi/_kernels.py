"""Numba kernels of the value iteration: N-D multilinear interpolation and the Bellman backup.

Both work on a flat C-ordered value array ``values`` of a regular grid with ``shape``/``strides``
(in elements). A query point is given by its *grid coordinates* ``c`` (one float per axis, node
``k`` of axis ``d`` at ``c[d] == k``), already clamped into ``[0, n_d - 1]`` on an ordinary axis and
reduced into ``[0, n_d)`` on a periodic one, where the cell ``[n_d - 1, n_d)`` joins the last node
to node 0. Keeping the grid geometry out of the kernels keeps them generic in the dimension.
"""

from __future__ import annotations

import types

import numba
import numpy as np

MODE_MAX = 0
MODE_BOLTZMANN = 1

_OPTS = dict(cache=True, nogil=True, fastmath=False)


@numba.njit(inline="always", **_OPTS)
def _axis(x, n, periodic):
    """Lower node, upper node and fraction of coordinate ``x`` on an axis of ``n`` nodes."""
    i = int(x)
    if periodic:
        if i > n - 1:
            i = n - 1
        j = i + 1
        if j == n:
            j = 0
    else:
        if i > n - 2:
            i = n - 2
        j = i + 1
    return i, j, x - i


@numba.njit(inline="always", **_OPTS)
def _interp_one(values, shape, strides, periodic, c, idx, w):
    """Multilinear interpolation at one point; ``idx``/``w`` are scratch buffers of 2**D entries."""
    dim = shape.shape[0]
    idx[0] = 0
    w[0] = 1.0
    m = 1
    for d in range(dim):
        i, j, f = _axis(np.float64(c[d]), shape[d], periodic[d])   # coordinates are >= 0 (module docstring)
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
        total += w[k] * values[idx[k]]
    return total




@numba.njit(inline="always", **_OPTS)
def _interp3(values, shape, strides, periodic, c):
    """The 3-D case of :func:`_interp_one` written out (about twice as fast)."""
    i0, j0, f0 = _axis(np.float64(c[0]), shape[0], periodic[0])
    i1, j1, f1 = _axis(np.float64(c[1]), shape[1], periodic[1])
    i2, j2, f2 = _axis(np.float64(c[2]), shape[2], periodic[2])
    a0, b0 = i0 * strides[0], j0 * strides[0]
    a1, b1 = i1 * strides[1], j1 * strides[1]
    a2, b2 = i2 * strides[2], j2 * strides[2]
    g2 = 1.0 - f2
    v00 = values[a0 + a1 + a2] * g2 + values[a0 + a1 + b2] * f2
    v01 = values[a0 + b1 + a2] * g2 + values[a0 + b1 + b2] * f2
    v10 = values[b0 + a1 + a2] * g2 + values[b0 + a1 + b2] * f2
    v11 = values[b0 + b1 + a2] * g2 + values[b0 + b1 + b2] * f2
    g1 = 1.0 - f1
    return (v00 * g1 + v01 * f1) * (1.0 - f0) + (v10 * g1 + v11 * f1) * f0


@numba.njit(inline="always", **_OPTS)
def _interp(values, shape, strides, periodic, c, idx, w):
    if shape.shape[0] == 3:
        return _interp3(values, shape, strides, periodic, c)
    return _interp_one(values, shape, strides, periodic, c, idx, w)


def _interpolate(values, shape, strides, periodic, coords):
    """Interpolated values at ``coords`` ``(P, D)``; returns ``(P,)`` float64."""
    npts = coords.shape[0]
    corners = 1 << shape.shape[0]
    out = np.empty(npts)
    for p in numba.prange(npts):
        idx = np.empty(corners, dtype=np.int64)
        w = np.empty(corners)
        out[p] = _interp(values, shape, strides, periodic, coords[p], idx, w)
    return out


def _q_values(values, shape, strides, periodic, coords, terminal, discount):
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
                out[p, a] = discount * _interp(values, shape, strides, periodic, coords[p, a], idx, w)
    return out


def _backup(values, shape, strides, periodic, coords, terminal, discount, mode, scale):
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
                qa = discount * _interp(values, shape, strides, periodic, coords[p, a], idx, w)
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


# Parallel versions for big batches; serial ones for small batches, where waking the thread pool
# costs more than the work (the greedy policy queries a few hundred points per env step).
PARALLEL_MIN_WORK = 1 << 15

def _variant(fn, parallel: bool):
    """A separately named copy of ``fn`` compiled serial or parallel. The copy matters: numba's
    on-disk cache is keyed by the function's name and line, not by the ``parallel`` flag."""
    suffix = "_parallel" if parallel else "_serial"
    copy = types.FunctionType(fn.__code__, fn.__globals__, fn.__name__ + suffix, fn.__defaults__, fn.__closure__)
    copy.__qualname__ = fn.__qualname__ + suffix
    return numba.njit(parallel=parallel, **_OPTS)(copy)


_interpolate_par, _interpolate_ser = _variant(_interpolate, True), _variant(_interpolate, False)
_q_values_par, _q_values_ser = _variant(_q_values, True), _variant(_q_values, False)
_backup_par, _backup_ser = _variant(_backup, True), _variant(_backup, False)


def interpolate(values, shape, strides, periodic, coords):
    """Interpolated values at ``coords`` ``(P, D)``; returns ``(P,)`` float64."""
    fn = _interpolate_par if coords.shape[0] >= PARALLEL_MIN_WORK else _interpolate_ser
    return fn(values, shape, strides, periodic, coords)


def q_values(values, shape, strides, periodic, coords, terminal, discount):
    """Q ``(P, A)``: ``terminal[p, a]`` where it is not NaN, else ``discount * V(coords[p, a])``."""
    fn = _q_values_par if terminal.size >= PARALLEL_MIN_WORK else _q_values_ser
    return fn(values, shape, strides, periodic, coords, terminal, discount)


def backup(values, shape, strides, periodic, coords, terminal, discount, mode, scale):
    """One Bellman backup of ``P`` states over ``A`` actions; returns the new values ``(P,)``.

    ``mode`` 0: ``max_a Q``; 1: Boltzmann ``sum_a p_a Q_a`` with ``p ∝ exp(Q / scale)``.
    """
    fn = _backup_par if terminal.size >= PARALLEL_MIN_WORK else _backup_ser
    return fn(values, shape, strides, periodic, coords, terminal, discount, mode, scale)
