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

``MBBPPO._update`` is SB3's PPO update written out (same minibatches, same arithmetic: with the
defaults it leaves bit-identical weights) plus the reference code's options (``mbb_suite.rl.protocol``):
``kl_stop`` skips an epoch's remaining minibatches once a minibatch's mean KL(old || new) reaches it;
``policy_loss="pg"`` is the reference's A2C objective -mean(A log pi) (no ratio, no clipping);
``forced_reset`` resets the env at every rollout cut (the cut episode is bootstrapped with V(s_cut),
the env's step counter carried over; ``"fresh"``: restarted); a features extractor with ``update`` (a running normaliser) is
updated with each rollout's observations before the update.

An MBB run can also train a *ghost* V^pi (``policy_kwargs=dict(ghost_critic=True)``, as the
reference code did): a 64-64 tanh critic fitted to its own TD(lambda) returns every iteration but
never used for the advantages. It gives the baseline's advantages on the MBB run's own samples
(figures 5 and 6) and V^pi along replayed paths. It draws its initial weights and minibatches from
its own generators, so a run with a ghost takes exactly the same policy steps as one without.
"""

from __future__ import annotations

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.policies import ActorCriticPolicy

from mbb_suite.rl.common import PerTensorClippedAdam

VARIANTS = ("baseline", "vi-fixed", "vi-update", "mpc-fixed", "mpc-update")


def gae(rewards: np.ndarray, values: np.ndarray, episode_starts: np.ndarray, last_values: np.ndarray,
        last_dones: np.ndarray, gamma: float, lam: float) -> np.ndarray:
    """GAE(lambda) advantages ``(T, n_envs)`` exactly as SB3's buffer computes them, for any values.

    ``episode_starts[t]`` marks that step t began an episode; ``last_values``/``last_dones`` are the
    value of and the done flag after the last step (the rollout cut)."""
    advantages = np.zeros_like(rewards, dtype=np.float64)
    running = np.zeros(rewards.shape[1:])
    for t in reversed(range(len(rewards))):
        next_non_terminal = 1.0 - (last_dones if t == len(rewards) - 1 else episode_starts[t + 1])
        next_values = last_values if t == len(rewards) - 1 else values[t + 1]
        delta = rewards[t] + gamma * next_values * next_non_terminal - values[t]
        running = delta + gamma * lam * next_non_terminal * running
        advantages[t] = running
    return advantages


def _ghost_network(features_dim: int) -> torch.nn.Module:
    seed = torch.initial_seed() % 2**31
    with torch.random.fork_rng(devices=[]):    # the policy's own random stream is left untouched
        torch.manual_seed(seed + 7919)
        return torch.nn.Sequential(torch.nn.Linear(features_dim, 64), torch.nn.Tanh(), torch.nn.Linear(64, 64),
                                   torch.nn.Tanh(), torch.nn.Linear(64, 1))


class MBBPolicy(ActorCriticPolicy):
    """SB3's actor-critic policy whose critic is a given model-based value ``value_model``.

    ``value_model`` is a torch module mapping raw observations ``(N, obs_dim)`` to ``(N, 1)``.
    SB3's own value head is not built into the graph (its output is never used).
    """

    def __init__(self, observation_space, action_space, lr_schedule, *args, value_model: torch.nn.Module,
                 ghost_critic: bool = False, **kwargs):
        super().__init__(observation_space, action_space, lr_schedule, *args, **kwargs)
        self.value_model = value_model
        self.ghost = _ghost_network(self.features_dim) if ghost_critic else None
        # SB3 built the optimiser before V^M was attached: rebuild it so "update" variants can train V^M.
        # The ghost has its own optimiser (MBBPPO), so PPO's loss never moves it.
        params = [p for name, p in self.named_parameters() if not name.startswith("ghost.")]
        self.optimizer = self.optimizer_class(params, lr=lr_schedule(1), **self.optimizer_kwargs)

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

    def ghost_values(self, obs: torch.Tensor) -> torch.Tensor:
        """The ghost V^pi of ``obs`` (raw observations), ``(N, 1)``."""
        if self.ghost is None:
            raise ValueError("this policy has no ghost critic (policy_kwargs ghost_critic=True)")
        return self.ghost(self.extract_features(obs, self.vf_features_extractor))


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
        self.batch_indices = None
        super().__init__(*args, **kwargs)

    def get(self, batch_size: int | None = None):
        """SB3's minibatch generator (the same permutation from numpy's global stream), which also
        exposes the current minibatch's flat indices as ``batch_indices``."""
        assert self.full, ""
        indices = np.random.permutation(self.buffer_size * self.n_envs)
        if not self.generator_ready:
            for name in ("observations", "actions", "values", "log_probs", "advantages", "returns"):
                self.__dict__[name] = self.swap_and_flatten(self.__dict__[name])
            self.generator_ready = True
        if batch_size is None:
            batch_size = self.buffer_size * self.n_envs
        start = 0
        while start < self.buffer_size * self.n_envs:
            self.batch_indices = indices[start:start + batch_size]
            yield self._get_samples(self.batch_indices)
            start += batch_size

    def reset(self) -> None:
        super().reset()
        self.raw_advantages = np.zeros_like(self.advantages)
        self.mc_returns = np.zeros_like(self.advantages)
        self.ghost_values = self.ghost_raw_advantages = None   # set by MBBPPO when it trains a ghost V^pi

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


def check_mbb_arguments(variant: str, value_model, kl_stop, policy_loss: str, forced_reset) -> None:
    """Refuse MBB-PPO settings that make no sense (``ValueError`` naming the argument); shared by
    :class:`MBBPPO` and the batched engine."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown variant {variant!r}, expected one of {VARIANTS}")
    if (variant == "baseline") != (value_model is None):
        raise ValueError(f"variant {variant!r} {'takes no' if variant == 'baseline' else 'needs a'} value_model")
    if policy_loss not in ("clip", "pg"):
        raise ValueError(f"policy_loss must be 'clip' (PPO) or 'pg' (A2C), got {policy_loss!r}")
    if not (isinstance(forced_reset, bool) or forced_reset == "fresh"):   # not 0/1: the counter rule reads `is True`
        raise ValueError(f"forced_reset must be False, True (keep the step counter) or 'fresh', got {forced_reset!r}")
    if kl_stop is not None and not kl_stop > 0:
        raise ValueError(f"kl_stop must be None or > 0, got {kl_stop!r}")


class MBBPPO(PPO):
    """PPO whose baseline is V^M (``variant`` != "baseline") or its learned V^pi ("baseline").

    ``value_model`` is required for the MBB variants and must not be given for ``baseline``.
    """

    def __init__(self, policy, env, *, variant: str = "baseline", value_model: torch.nn.Module | None = None,
                 kl_stop: float | None = None, policy_loss: str = "clip", forced_reset: "bool | str" = False, **kwargs):
        check_mbb_arguments(variant, value_model, kl_stop, policy_loss, forced_reset)
        for key in ("target_kl", "clip_range_vf"):
            if kwargs.get(key) is not None:
                raise ValueError(f"MBBPPO does not use SB3's {key}; use kl_stop (the reference's KL stop)")
        self.variant = variant
        self.kl_stop, self.policy_loss, self.forced_reset = kl_stop, policy_loss, forced_reset
        self.epochs_stopped: list[int] = []   # per update: epochs that the KL stop cut short
        self._cut_pending = False
        self.vm_updates: list[bool] = []
        self.batch_hooks: list = []   # called as hook(model) with each full batch, before the update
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

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "batch_hooks", "ghost_optimizer", "_ghost_rng", "_cut_pending"]

    @staticmethod
    def saved_kl_stops(path) -> list[int] | None:
        """Per update, the epochs the KL stop cut short in the model saved at ``path`` (read from the zip's
        data, without loading the networks); None when that model has no KL stop."""
        import zipfile

        from stable_baselines3.common.save_util import json_to_data

        with zipfile.ZipFile(path) as archive:
            data = json_to_data(archive.read("data").decode())
        if data.get("kl_stop") is None:
            return None
        return [int(k) for k in data.get("epochs_stopped", [])]

    @property
    def ghost(self) -> torch.nn.Module | None:
        return getattr(getattr(self, "policy", None), "ghost", None)   # no policy yet while SB3 loads

    def v_pi(self, obs: torch.Tensor) -> torch.Tensor | None:
        """V^pi of raw observations: the learned critic (``baseline``), the ghost, or None (no ghost)."""
        if self.variant == "baseline":
            return self.policy.predict_values(obs)
        return self.policy.ghost_values(obs) if self.ghost is not None else None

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

    def _train_ghost(self) -> None:
        """Ghost advantages on this batch, then fit the ghost to its TD(lambda) returns (PPO's epochs)."""
        if not hasattr(self, "ghost_optimizer"):   # built on first use (and again after a load: not saved)
            settings = {"eps": 1e-5, "max_grad_norm": 0.5, **self.policy.optimizer_kwargs}
            self.ghost_optimizer = PerTensorClippedAdam(self.ghost.parameters(), lr=self.lr_schedule(1), **settings)
            self._ghost_rng = np.random.default_rng(self.seed)
        buffer = self.rollout_buffer
        obs = torch.as_tensor(buffer.observations.reshape(-1, *self.observation_space.shape), device=self.device)
        with torch.no_grad():
            values = self.policy.ghost_values(obs).cpu().numpy().reshape(buffer.buffer_size, buffer.n_envs)
            last = self.policy.ghost_values(torch.as_tensor(self._last_obs, device=self.device)).cpu().numpy().ravel()
        advantages = gae(buffer.rewards, values, buffer.episode_starts, last,
                         np.asarray(self._last_episode_starts, dtype=np.float32), self.gamma, self.gae_lambda)
        buffer.ghost_values, buffer.ghost_raw_advantages = values, advantages
        targets = torch.as_tensor((advantages + values).reshape(-1, 1), dtype=torch.float32, device=self.device)
        for _ in range(self.n_epochs):
            order = self._ghost_rng.permutation(len(obs))
            for start in range(0, len(obs), self.batch_size):
                idx = order[start:start + self.batch_size]
                loss = torch.nn.functional.mse_loss(self.policy.ghost_values(obs[idx]), targets[idx])
                self.ghost_optimizer.zero_grad()
                loss.backward()
                self.ghost_optimizer.step()
        self.ghost_optimizer.zero_grad()

    def collect_rollouts(self, env, callback, rollout_buffer, n_rollout_steps: int) -> bool:
        """SB3's rollout collection; with ``forced_reset`` the env is first reset at the cut of the previous
        rollout (not at the first one of a ``learn`` call), keeping its step counter (``"fresh"``: not)."""
        if self.forced_reset and getattr(self, "_cut_pending", False):
            env.set_options({"keep_step_count": self.forced_reset is True})
            self._last_obs = env.reset()
            self._last_episode_starts = np.ones((env.num_envs,), dtype=bool)
        self._cut_pending = True
        return super().collect_rollouts(env, callback, rollout_buffer, n_rollout_steps)

    def _setup_learn(self, *args, **kwargs):
        self._cut_pending = False   # a learn() call starts from a fresh reset (SB3's)
        return super()._setup_learn(*args, **kwargs)

    def _renormalise(self, extractor) -> None:
        """Add the batch to the running normaliser, then recompute the rollout's log-probabilities with
        the renormalised policy: the reference's old policy is the current one after the normaliser
        update, so every update starts at ratio 1 and KL 0."""
        buffer = self.rollout_buffer
        extractor.update(buffer.observations)
        shape = buffer.log_probs.shape
        obs = torch.as_tensor(buffer.observations.reshape(-1, *self.observation_space.shape), device=self.device)
        actions = torch.as_tensor(buffer.actions.reshape(-1, *self.action_space.shape), device=self.device)
        with torch.no_grad():
            log_probs = self.policy.get_distribution(obs).log_prob(actions)
        buffer.log_probs = log_probs.cpu().numpy().reshape(shape)

    def _old_distribution(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of the rollout policy at every (flattened) batch observation, before the update."""
        buffer = self.rollout_buffer
        obs = buffer.observations if buffer.generator_ready else buffer.swap_and_flatten(buffer.observations)
        with torch.no_grad():
            dist = self.policy.get_distribution(torch.as_tensor(obs, device=self.device)).distribution
        return dist.mean, dist.stddev

    def _update(self) -> None:
        """SB3's PPO update (``PPO.train``) written out, with the KL stop and the A2C objective."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        clip_range = self.clip_range(self._current_progress_remaining)
        buffer = self.rollout_buffer
        old_mean, old_std = self._old_distribution() if self.kl_stop is not None else (None, None)
        pg_losses, value_losses, kls, stopped = [], [], [], 0
        for _epoch in range(self.n_epochs):
            for data in buffer.get(self.batch_size):
                values, log_prob, _entropy = self.policy.evaluate_actions(data.observations, data.actions)
                values, advantages = values.flatten(), data.advantages
                if self.policy_loss == "clip":
                    ratio = torch.exp(log_prob - data.old_log_prob)
                    policy_loss = -torch.min(advantages * ratio,
                                             advantages * torch.clamp(ratio, 1 - clip_range, 1 + clip_range)).mean()
                else:   # the reference's A2C: the plain score-function loss, no ratio
                    policy_loss = -(advantages * log_prob).mean()
                value_loss = torch.nn.functional.mse_loss(data.returns, values)
                loss = policy_loss + self.vf_coef * value_loss   # entropy coefficient 0 (D8)
                if self.ent_coef:
                    loss = loss - self.ent_coef * _entropy.mean()
                pg_losses.append(policy_loss.item())
                value_losses.append(value_loss.item())
                if self.kl_stop is not None:
                    idx = torch.as_tensor(buffer.batch_indices)
                    with torch.no_grad():
                        new = self.policy.get_distribution(data.observations).distribution
                        old = torch.distributions.Normal(old_mean[idx], old_std[idx])
                        kl = torch.distributions.kl_divergence(old, new).sum(-1).mean().item()
                    kls.append(kl)
                    if kl >= self.kl_stop:   # skip this epoch's remaining minibatches
                        stopped += 1
                        break
                self.policy.optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
                self.policy.optimizer.step()
            self._n_updates += 1
        self.epochs_stopped.append(stopped)
        self.logger.record("train/policy_gradient_loss", float(np.mean(pg_losses)))
        self.logger.record("train/value_loss", float(np.mean(value_losses)))
        if kls:
            self.logger.record("train/kl", float(np.mean(kls)))
            self.logger.record("train/epochs_kl_stopped", stopped)
        self.logger.record("train/std", torch.exp(self.policy.log_std).mean().item())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def train(self) -> None:
        extractor = self.policy.features_extractor
        if hasattr(extractor, "update"):   # a running normaliser: updated with the batch before the update,
            self._renormalise(extractor)   # and the old policy re-evaluated with it (as Baselines' oldpi)
        if self.ghost is not None:
            self._train_ghost()
        for hook in self.batch_hooks:
            hook(self)
        if self.variant != "baseline":
            update = self.variant.endswith("-update") and self.update_rule_fires()
            self._set_vm_trainable(update)
            self.vm_updates.append(update)
            self.logger.record("mbb/vm_updated", int(update))
        self._update()
        if self.variant != "baseline":
            self._set_vm_trainable(False)
