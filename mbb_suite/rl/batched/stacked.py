"""Parameters of N learners on a leading learner axis, and their per-learner optimiser.

:class:`FlatParams` keeps every trainable tensor of one learner in one row of an ``(N, P)`` leaf
tensor: the networks see views of it (``split`` then ``view``, so autograd returns one ``(N, P)``
gradient), and gradient clipping and Adam work on whole rows. :class:`BatchedAdam` is
``torch.optim.Adam``'s single-tensor arithmetic (the one it runs on CPU) with a step count per learner
and a mask: a learner outside the mask keeps its parameters and moments exactly as they were.
:func:`clip_per_tensor` is :class:`mbb_suite.rl.common.PerTensorClippedAdam`'s clipping (each tensor's
gradient to norm ``max_norm``), :func:`clip_global` SB3's ``clip_grad_norm_`` over all of a learner's
tensors, both per learner.

A linear layer is stored as SB3 stores it, ``weight (out, in)`` and ``bias (out,)``, and applied as
``baddbmm(bias, x, weight^T)`` on ``x (N, M, in)``: learner k's rows only ever meet learner k's weights,
so its numbers do not depend on how many learners share the batch.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch


class FlatParams:
    """Named tensors of N learners in one ``(N, P)`` leaf ``data`` (float32), ``requires_grad``.

    ``specs`` is a list of ``(name, shape)`` per learner (no learner axis). :meth:`tensors` returns the
    differentiable ``(N, *shape)`` views of one forward pass; :meth:`row` / :meth:`load_row` copy
    learner k's tensors out of / into the buffer by name."""

    def __init__(self, n_learners: int, specs: Sequence[tuple[str, tuple[int, ...]]]):
        self.n = int(n_learners)
        self.names = [name for name, _ in specs]
        self.shapes = [tuple(int(s) for s in shape) for _, shape in specs]
        self.sizes = [math.prod(shape) for shape in self.shapes]
        self.offsets = list(np.cumsum([0, *self.sizes])[:-1])
        self.size = int(sum(self.sizes))
        self.data = torch.zeros(self.n, self.size, requires_grad=True)
        self.data.grad = torch.zeros(self.n, self.size)
        self._sizes_tensor = torch.as_tensor(self.sizes)

    def tensors(self) -> dict[str, torch.Tensor]:
        """``{name: (N, *shape)}`` views of ``data`` (differentiable)."""
        pieces = self.data.split(self.sizes, dim=1)
        return {name: piece.view(self.n, *shape) for name, piece, shape in zip(self.names, pieces, self.shapes)}

    @torch.no_grad()
    def row(self, k: int) -> dict[str, torch.Tensor]:
        """Learner k's tensors (fresh copies)."""
        return {name: self.data[k, o:o + s].reshape(shape).clone()
                for name, o, s, shape in zip(self.names, self.offsets, self.sizes, self.shapes)}

    @torch.no_grad()
    def load_row(self, k: int, tensors: dict[str, torch.Tensor]) -> None:
        """Copy ``tensors`` (by name, every name) into learner k's row."""
        missing = set(self.names) - set(tensors)
        if missing:
            raise KeyError(f"load_row: no tensor for {sorted(missing)}")
        for name, o, s, shape in zip(self.names, self.offsets, self.sizes, self.shapes):
            value = torch.as_tensor(tensors[name], dtype=torch.float32)
            if tuple(value.shape) != shape:
                raise ValueError(f"load_row: {name} has shape {tuple(value.shape)}, expected {shape}")
            self.data[k, o:o + s] = value.reshape(-1)

    def zero_grad(self) -> None:
        self.data.grad.zero_()   # kept (not None): autograd adds into it in place

    def tensor_norms(self) -> torch.Tensor:
        """``(N, n_tensors)``: the 2-norm of each learner's gradient of each tensor (``vector_norm`` along a
        row's segment: bitwise the norm ``clip_grad_norm_`` takes of that one tensor)."""
        grad = self.data.grad
        return torch.stack([torch.linalg.vector_norm(grad[:, o:o + s], 2.0, dim=1)
                            for o, s in zip(self.offsets, self.sizes)], dim=1)


def clip_per_tensor(params: FlatParams, max_norm: float) -> None:
    """Each learner's gradient of each tensor scaled to norm ``max_norm`` at most:
    ``g *= min(max_norm / (||g|| + 1e-6), 1)`` (``PerTensorClippedAdam``: ``clip_grad_norm_([p])``; the norm
    of a one-tensor list is that tensor's norm)."""
    norms = params.tensor_norms()
    coef = torch.clamp(max_norm / (norms + 1e-6), max=1.0)
    params.data.grad.mul_(coef.repeat_interleave(params._sizes_tensor, dim=1))


def clip_global(groups: Sequence[tuple[FlatParams, torch.Tensor]], max_norm: float) -> None:
    """SB3's ``clip_grad_norm_(policy.parameters(), max_norm)`` per learner, over the tensors of every
    ``(params, with_grad)`` group whose learners' mask ``with_grad (N,)`` is set (a frozen V^M has no
    gradient and is not counted). No-op for ``max_norm = inf`` (the coefficient clamps to exactly 1)."""
    if math.isinf(max_norm):
        return
    norms = torch.cat([p.tensor_norms() * m.to(torch.float32).unsqueeze(1) for p, m in groups], dim=1)
    total = torch.linalg.vector_norm(norms, 2.0, dim=1)
    coef = torch.clamp(max_norm / (total + 1e-6), max=1.0).unsqueeze(1)
    for p, _ in groups:
        p.data.grad.mul_(coef)


class BatchedAdam:
    """Adam on the rows of a :class:`FlatParams`, one step count per learner.

    The arithmetic of ``torch.optim.Adam`` (``_single_tensor_adam``, no weight decay, no amsgrad)::

        step += 1;  m.lerp_(g, 1 - beta1);  v = v * beta2 + (1 - beta2) g^2
        denom = sqrt(v) / sqrt(1 - beta2^step) + eps
        p += (-lr / (1 - beta1^step)) * m / denom

    :meth:`step` updates the learners in ``mask`` only; the others keep parameters, moments and step
    count (a learner whose epoch the KL stop ended, a V^M whose update rule did not fire)."""

    def __init__(self, params: FlatParams, lr: float, betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.params, self.lr, self.eps = params, float(lr), float(eps)
        self.beta1, self.beta2 = (float(b) for b in betas)
        self.exp_avg = torch.zeros(params.n, params.size)
        self.exp_avg_sq = torch.zeros(params.n, params.size)
        self.steps = np.zeros(params.n, dtype=np.int64)

    @torch.no_grad()
    def step(self, mask: "np.ndarray | None" = None) -> None:
        n = self.params.n
        rows = np.arange(n) if mask is None else np.flatnonzero(mask)
        if len(rows) == 0:
            return
        self.steps[rows] += 1
        steps = [float(s) for s in self.steps[rows]]
        step_size = [-(self.lr / (1 - self.beta1 ** s)) for s in steps]
        bc2_sqrt = [(1 - self.beta2 ** s) ** 0.5 for s in steps]
        neg_step = torch.tensor(step_size, dtype=torch.float32).unsqueeze(1)
        bc2 = torch.tensor(bc2_sqrt, dtype=torch.float32).unsqueeze(1)
        data, grad = self.params.data.data, self.params.data.grad
        if len(rows) == n:
            p, g, m, v = data, grad, self.exp_avg, self.exp_avg_sq
        else:
            idx = torch.as_tensor(rows)
            p, g, m, v = data[idx], grad[idx], self.exp_avg[idx], self.exp_avg_sq[idx]
        m.lerp_(g, 1 - self.beta1)
        v.mul_(self.beta2).addcmul_(g, g, value=1 - self.beta2)
        denom = (v.sqrt() / bc2).add_(self.eps)
        p.add_((m * neg_step) / denom)   # addcdiv's order: value * m / denom, then added
        if len(rows) != n:
            data[idx], self.exp_avg[idx], self.exp_avg_sq[idx] = p, m, v

    @torch.no_grad()
    def load_row(self, k: int, exp_avg: "dict[str, torch.Tensor] | None", exp_avg_sq: "dict[str, torch.Tensor] | None",
                 step: int) -> None:
        """Set learner k's moments (by tensor name; None: zeros) and step count."""
        for buffer, values in ((self.exp_avg, exp_avg), (self.exp_avg_sq, exp_avg_sq)):
            for name, o, s in zip(self.params.names, self.params.offsets, self.params.sizes):
                buffer[k, o:o + s] = 0.0 if values is None else torch.as_tensor(values[name]).reshape(-1)
        self.steps[k] = int(step)


ACTIVATIONS = {torch.nn.Tanh: torch.tanh, torch.nn.ReLU: torch.relu}


def linear_specs(prefix: str, sizes: Sequence[int]) -> list[tuple[str, tuple[int, ...]]]:
    """``(name, shape)`` of an MLP's layers ``sizes[0] -> ... -> sizes[-1]``: ``{prefix}{i}.weight (out, in)``
    and ``{prefix}{i}.bias (out,)`` for layer i."""
    specs = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        specs += [(f"{prefix}{i}.weight", (b, a)), (f"{prefix}{i}.bias", (b,))]
    return specs


def layer_specs(layers: Sequence[str], sizes: Sequence[int]) -> list[tuple[str, tuple[int, ...]]]:
    """``(name, shape)`` of the linear layers named ``layers`` (SB3's module names, e.g. ``actor.mu.0``),
    ``sizes[0] -> ... -> sizes[-1]``: ``{name}.weight (out, in)`` and ``{name}.bias (out,)``."""
    specs = []
    for name, (a, b) in zip(layers, zip(sizes[:-1], sizes[1:])):
        specs += [(f"{name}.weight", (b, a)), (f"{name}.bias", (b,))]
    return specs


def mlp(x: torch.Tensor, tensors: dict[str, torch.Tensor], layers: Sequence[str], activation,
        last_activation: bool = False) -> torch.Tensor:
    """``x (N, M, in)`` through the stacked linear layers named ``layers`` (``{name}.weight (N, out, in)``,
    ``{name}.bias (N, out)`` in ``tensors``), ``activation`` between them (and after the last one with
    ``last_activation``)."""
    for i, name in enumerate(layers):
        w, b = tensors[f"{name}.weight"], tensors[f"{name}.bias"]
        if w.shape[1] == 1:   # a one-wide output is padded to two: MKL's single-column path for one learner
            w, b = torch.cat([w, torch.zeros_like(w)], 1), torch.cat([b, torch.zeros_like(b)], 1)   # differs
            x = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))[..., :1]                     # from N > 1's
        else:
            x = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
        if i < len(layers) - 1 or last_activation:
            x = activation(x)
    return x
