"""The regular N-D grid V^M lives on: its nodes, and the grid coordinates of a state that the
multilinear interpolation (:mod:`mbb_suite.vi._kernels`) reads (periodic axes wrap, the others clamp
to the grid edge)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Grid:
    """A regular grid. An ordinary axis has ``size`` nodes from ``low`` to ``high`` inclusive; a
    periodic axis has ``size`` nodes ``low + k (high − low) / size`` (``high`` is ``low`` again)."""

    low: tuple[float, ...]
    high: tuple[float, ...]
    size: tuple[int, ...]
    periodic: tuple[bool, ...]

    @property
    def ndim(self) -> int:
        return len(self.size)

    @property
    def n_nodes(self) -> int:
        return int(np.prod(self.size))

    @property
    def spacing(self) -> np.ndarray:
        span = np.subtract(self.high, self.low)
        div = np.where(self.periodic, self.size, np.subtract(self.size, 1))
        return span / div

    @property
    def axes(self) -> list[np.ndarray]:
        return [lo + h * np.arange(n) for lo, h, n in zip(self.low, self.spacing, self.size)]

    def points(self) -> np.ndarray:
        """All nodes ``(n_nodes, D)`` in C order of the value array."""
        mesh = np.meshgrid(*self.axes, indexing="ij")
        return np.stack([m.ravel() for m in mesh], axis=-1)

    def coords(self, states: np.ndarray) -> np.ndarray:
        """Grid coordinates ``(..., D)`` of states: periodic axes reduced into ``[0, n)``, the others
        clamped into ``[0, n − 1]`` (the documented edge clamp)."""
        c = (np.asarray(states, dtype=float) - np.asarray(self.low)) / self.spacing
        for d, (n, per) in enumerate(zip(self.size, self.periodic)):
            col = c[..., d]
            if per:
                col -= n * np.floor(col / n)
                col[col >= n] = 0.0             # -tiny reduces to n - tiny, which rounds to n
            else:
                np.clip(col, 0.0, n - 1.0, out=col)
        return c

    def kernel_args(self):
        shape = np.asarray(self.size, dtype=np.int64)
        strides = np.ones(self.ndim, dtype=np.int64)
        for d in range(self.ndim - 2, -1, -1):
            strides[d] = strides[d + 1] * shape[d + 1]
        return shape, strides, np.asarray(self.periodic, dtype=np.bool_)

    def to_dict(self) -> dict:
        return {"low": list(map(float, self.low)), "high": list(map(float, self.high)),
                "size": list(map(int, self.size)), "periodic": list(map(bool, self.periodic))}
