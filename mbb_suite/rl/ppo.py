"""PPO with a model-based baseline (MBB), on stable-baselines3 without forking it.

Reading order: ``MBBPolicy`` puts V^M wherever SB3's PPO reads a value -- the per-step values stored
in the rollout, the bootstrap at the rollout cut and SB3's time-limit bootstrap (all three go through
``forward``/``predict_values``) and the value loss (``evaluate_actions``). So SB3's own GAE computes

    A_t = G_t^lambda - V^M(s_t),     and with lambda = 1:  A_t = G_t^MC - V^M(s_t)   (paper Eq. 1)

``MBBRolloutBuffer`` adds what MBB needs on top of SB3's buffer: the raw (unstandardised) advantages,
the Monte-Carlo returns of the batch for the "update" rule, and the per-batch standardisation of D8.
``MBBPPO.train`` applies the update rule: "fixed" never trains V^M; "update" lets the value loss
fine-tune V^M only in iterations whose summed Monte-Carlo returns reach the summed V^M predictions
(reference code rule, D8), and logs ``mbb/vm_updated``. ``baseline`` is plain PPO with its learned
V^pi, through the same buffer and optimiser, so the arms differ only in the baseline.
"""

from __future__ import annotations

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.policies import ActorCriticPolicy

VARIANTS = ("baseline", "vi-fixed", "vi-update", "mpc-fixed", "mpc-update")


class MBBPolicy(ActorCriticPolicy):
    """SB3's actor-critic policy whose critic is a given model-based value ``value_model``.

    ``value_model`` is a torch module mapping raw observations ``(N, obs_dim)`` to ``(N, 1)``.
    SB3's own value head is not built into the graph (its output is never used).
    """

    def __init__(self, observation_space, action_space, lr_schedule, *args, value_model: torch.nn.Module, **kwargs):
        super().__init__(observation_space, action_space, lr_schedule, *args, **kwargs)
        self.value_model = value_model
        # SB3 built the optimiser before V^M was attached: rebuild it so "update" variants can train V^M.
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def _actions(self, obs):
        features = self.extract_features(obs, self.pi_features_extractor)
        distribution = self._get_action_dist_from_latent(self.mlp_extractor.forward_actor(features))
        return distribution

    def forward(self, obs, deterministic: bool = False):
        distribution = self._actions(obs)
        actions = distribution.get_actions(deterministic=deterministic)
        log_prob = distribution.log_prob(actions)
        return actions.reshape((-1, *self.action_space.shape)), self.value_model(obs), log_prob

    def predict_values(self, obs):
        return self.value_model(obs)

    def evaluate_actions(self, obs, actions):
        distribution = self._actions(obs)
        return self.value_model(obs), distribution.log_prob(actions), distribution.entropy()


class MBBRolloutBuffer(RolloutBuffer):
    """SB3's buffer plus raw advantages, Monte-Carlo returns and per-batch standardisation.

    After :meth:`compute_returns_and_advantage`:
    ``raw_advantages`` = GAE(lambda) advantages against whatever values the policy stored (V^M or V^pi);
    ``returns`` = raw_advantages + values (the TD(lambda) value target, as SB3);
    ``mc_returns`` = discounted returns to the episode end or the rollout cut (bootstrapped there with
    the stored value of the next state, as the reference code did);
    ``advantages`` = raw_advantages standardised over the whole batch (D8) when ``standardise``.
    """

    def __init__(self, *args, standardise: bool = True, **kwargs):
        self.standardise = standardise
        super().__init__(*args, **kwargs)

    def reset(self) -> None:
        super().reset()
        self.raw_advantages = np.zeros_like(self.advantages)
        self.mc_returns = np.zeros_like(self.advantages)

    def compute_returns_and_advantage(self, last_values: torch.Tensor, dones: np.ndarray) -> None:
        super().compute_returns_and_advantage(last_values, dones)
        self.raw_advantages = self.advantages.copy()
        running = last_values.clone().cpu().numpy().flatten() * (1.0 - dones.astype(np.float32))
        for step in reversed(range(self.buffer_size)):
            running = self.rewards[step] + self.gamma * running
            self.mc_returns[step] = running
            running = running * (1.0 - self.episode_starts[step])
        if self.standardise:
            self.advantages = (self.advantages - self.advantages.mean()) / (self.advantages.std() + 1e-8)


class MBBPPO(PPO):
    """PPO whose baseline is V^M (``variant`` != "baseline") or its learned V^pi ("baseline").

    ``value_model`` is required for the MBB variants and must not be given for ``baseline``.
    """

    def __init__(self, policy, env, *, variant: str = "baseline", value_model: torch.nn.Module | None = None,
                 **kwargs):
        if variant not in VARIANTS:
            raise ValueError(f"unknown variant {variant!r}, expected one of {VARIANTS}")
        if (variant == "baseline") != (value_model is None):
            raise ValueError(f"variant {variant!r} {'takes no' if variant == 'baseline' else 'needs a'} value_model")
        self.variant = variant
        self.vm_updates: list[bool] = []
        kwargs.setdefault("rollout_buffer_class", MBBRolloutBuffer)
        kwargs["normalize_advantage"] = False  # standardised per batch in the buffer (D8)
        if value_model is not None:
            policy = MBBPolicy
            policy_kwargs = dict(kwargs.pop("policy_kwargs", None) or {})
            policy_kwargs["value_model"] = value_model
            kwargs["policy_kwargs"] = policy_kwargs
        super().__init__(policy, env, **kwargs)
        if value_model is not None:
            self._set_vm_trainable(False)

    @property
    def value_model(self) -> torch.nn.Module | None:
        return getattr(self.policy, "value_model", None)

    def _set_vm_trainable(self, flag: bool) -> None:
        for p in self.policy.value_model.parameters():
            p.requires_grad_(flag)

    def update_rule_fires(self) -> bool:
        """D8: fine-tune V^M this iteration iff sum of MC returns >= sum of V^M predictions."""
        buffer = self.rollout_buffer
        return bool(buffer.mc_returns.sum() >= buffer.values.sum())

    def train(self) -> None:
        if self.variant != "baseline":
            update = self.variant.endswith("-update") and self.update_rule_fires()
            self._set_vm_trainable(update)
            self.vm_updates.append(update)
            self.logger.record("mbb/vm_updated", int(update))
        super().train()
        if self.variant != "baseline":
            self._set_vm_trainable(False)
