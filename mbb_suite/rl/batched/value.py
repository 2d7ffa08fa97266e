"""V^M for N learners: the SB3 path's value object, evaluated on ``(N, M, obs_dim)`` observations.

* A network V^M -- :class:`mbb_suite.value.MLPValue`, the ``.pt`` artifact :func:`mbb_suite.value.load`
  returns, either wrapped in :class:`mbb_suite.value.ClippedValue` -- becomes :class:`StackedMLPValue`:
  one copy of its weights per learner in a :class:`~mbb_suite.rl.batched.stacked.FlatParams`, so an
  ``-update`` variant fine-tunes each learner's own copy (and a learner's values never depend on the
  other learners' rows).
* Anything else that maps ``(M, obs_dim)`` tensors to ``(M, 1)`` values (a VI grid,
  :class:`mbb_suite.value.GridValue`, any callable the SB3 path accepts) becomes :class:`CallableValue`:
  called once on all N x M rows, without gradient. It may not be trained (``-update`` with a callable
  that has trainable parameters raises ``NotImplementedError``); a learner's values are independent of
  its batch when the callable is row-wise (a grid is).
"""

from __future__ import annotations

import torch

from mbb_suite.rl.batched.stacked import FlatParams, linear_specs, mlp


def _structure(vm):
    """``(mlp, prefix, clip)`` of a network V^M (the MLPValue inside, its state-dict prefix within ``vm``,
    the ClippedValue range or None), or None for anything else."""
    from mbb_suite import value

    clip, node = None, vm
    if isinstance(node, value.ClippedValue):
        clip, node = (node.low, node.high), node.inner
    if isinstance(node, value._MLPArtifact):
        node = node.model
    if not isinstance(node, value.MLPValue):
        return None
    prefix = next(name for name, module in vm.named_modules() if module is node)
    return node, (prefix + "." if prefix else ""), clip


def batched_value(vm, n_learners: int, trainable: bool):
    """The batched form of ``vm`` (see the module docstring); ``trainable``: an ``-update`` variant."""
    structure = _structure(vm)
    if structure is not None:
        return StackedMLPValue(vm, *structure, n_learners)
    if trainable and isinstance(vm, torch.nn.Module) and next(iter(vm.parameters()), None) is not None:
        raise NotImplementedError(f"an -update variant fine-tunes V^M, but the batched engine can only train a "
                                  f"network V^M (MLPValue, optionally clipped), not a {type(vm).__name__} with "
                                  f"parameters")
    return CallableValue(vm)


class StackedMLPValue:
    """N copies of an MLPValue: ``V(obs) = head(tanh(...tanh(clip((obs - mean) / std, -5, 5))))``, then
    ``clamp(low, high)`` for a ClippedValue; ``params`` holds each learner's weights."""

    trainable_form = True

    def __init__(self, vm, network, prefix: str, clip, n_learners: int):
        linears = [m for m in network.net if isinstance(m, torch.nn.Linear)]
        acts = [m for m in network.net if not isinstance(m, torch.nn.Linear)]
        if not all(isinstance(a, torch.nn.Tanh) for a in acts) or len(acts) != len(linears) - 1:
            raise NotImplementedError(f"V^M network layers {network.net}: the batched engine expects Linear/Tanh")
        self.source, self.prefix, self.clip = vm, prefix, clip
        self.obs_mean, self.obs_std = network.obs_mean.clone(), network.obs_std.clone()
        sizes = [linears[0].in_features, *(m.out_features for m in linears)]
        self.n_layers = len(linears)
        self.params = FlatParams(n_learners, linear_specs("l", sizes))
        # the Sequential's index of each Linear (net.0, net.2, ...)
        self._names = {f"l{i}": f"net.{j}" for i, j in enumerate(
            j for j, m in enumerate(network.net) if isinstance(m, torch.nn.Linear))}
        self._template = {k: v.clone() for k, v in vm.state_dict().items()}
        for k in range(n_learners):
            self.load(k, vm)

    def __call__(self, obs: torch.Tensor, tensors: "dict | None" = None) -> torch.Tensor:
        """Values ``(N, M)`` of raw observations ``(N, M, D)`` (``tensors``: the views of this pass)."""
        tensors = self.params.tensors() if tensors is None else tensors
        x = ((obs - self.obs_mean) / self.obs_std).clamp(-5.0, 5.0)
        v = mlp(x, tensors, [f"l{i}" for i in range(self.n_layers)], torch.tanh).squeeze(-1)
        return v if self.clip is None else v.clamp(*self.clip)

    def _sb3_name(self, name: str) -> str:
        layer, field = name.split(".")
        return f"{self.prefix}{self._names[layer]}.{field}"

    def load(self, k: int, vm) -> None:
        """Learner k's copy from a V^M object of the same structure."""
        state = vm.state_dict()
        self.params.load_row(k, {name: state[self._sb3_name(name)] for name in self.params.names})

    def state_dict(self, k: int) -> dict[str, torch.Tensor]:
        """Learner k's V^M as ``vm.state_dict()`` names it."""
        state = {key: value.clone() for key, value in self._template.items()}
        for name, value in self.params.row(k).items():
            state[self._sb3_name(name)] = value
        return state


class CallableValue:
    """A V^M callable on ``(M, D)`` tensors, evaluated on all ``N x M`` rows at once, without gradient."""

    trainable_form = False
    params = None

    def __init__(self, vm):
        self.source = vm

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor, tensors=None) -> torch.Tensor:
        n, m, d = obs.shape
        return torch.as_tensor(self.source(obs.reshape(n * m, d)), dtype=torch.float32).reshape(n, m)

    def state_dict(self, k: int) -> dict[str, torch.Tensor]:
        source = self.source
        return {key: value.clone() for key, value in source.state_dict().items()} if hasattr(source, "state_dict") else {}
