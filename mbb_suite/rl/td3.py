"""TD3 with a model-based target (MBB-TD3, paper appendix F), on stable-baselines3 without forking it.

SB3's TD3 regresses both critics to ``r + gamma (1 - d) min_i Q'_i(s', mu'(s') + noise)``. MBB-TD3
swaps the target critics for V^M: :class:`ModelValueTarget` returns ``V^M(s')`` for every target
critic and any action, so the same code computes

    y = r + gamma (1 - d) V^M(s')        for both critics (docs/design.md D8)

and the target critics are never used. SB3 still runs its Polyak update over the target-critic
parameters; they live in a ``shadow`` copy that nothing reads, so V^M itself is never touched.
"""

from __future__ import annotations

import torch
from stable_baselines3 import TD3

VARIANTS = ("baseline", "vi-fixed", "mpc-fixed")


class ModelValueTarget(torch.nn.Module):
    """Stands in for TD3's target critics: ``(V^M(s'),) * n_critics`` whatever the action."""

    def __init__(self, shadow: torch.nn.Module, value_model: torch.nn.Module, n_critics: int):
        super().__init__()
        self.shadow = shadow                                  # keeps SB3's Polyak bookkeeping valid
        object.__setattr__(self, "_value_model", value_model)  # owned (and saved) by the policy
        self.n_critics = n_critics

    def forward(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, ...]:
        values = self._value_model(obs)
        return tuple(values for _ in range(self.n_critics))

    def set_training_mode(self, mode: bool) -> None:
        self.train(mode)


class MBBTD3(TD3):
    """TD3 (``variant="baseline"``) or MBB-TD3 with a frozen V^M target (``"vi-fixed"``/``"mpc-fixed"``)."""

    def __init__(self, policy, env, *, variant: str = "baseline", value_model: torch.nn.Module | None = None,
                 **kwargs):
        if variant not in VARIANTS:
            raise ValueError(f"unknown TD3 variant {variant!r}, expected one of {VARIANTS}")
        if (variant == "baseline") != (value_model is None):
            raise ValueError(f"variant {variant!r} {'takes no' if variant == 'baseline' else 'needs a'} value_model")
        self.variant, self.value_model = variant, value_model
        super().__init__(policy, env, **kwargs)

    def _setup_model(self) -> None:
        super()._setup_model()
        if self.value_model is not None:
            for p in self.value_model.parameters():
                p.requires_grad_(False)
            self.policy.value_model = self.value_model.to(self.device)
            self.policy.critic_target = ModelValueTarget(self.policy.critic_target, self.policy.value_model,
                                                         self.policy.critic.n_critics)
            self._create_aliases()
