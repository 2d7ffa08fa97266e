"""The bridge between :class:`~mbb_suite.rl.batched.td3.BatchedTD3` and the SB3 path: a batch of SB3
``MBBTD3`` models (:meth:`TD3Bridge.from_sb3`), one model's state into learner k (:meth:`TD3Bridge.load_sb3`)
and learner k back out as the state dict and optimiser state of an SB3 model (:meth:`TD3Bridge.to_sb3`,
:meth:`TD3Bridge.export_sb3`)."""

from __future__ import annotations

import copy
import torch
from stable_baselines3.common.noise import ActionNoise

from mbb_suite.rl.batched.bridge import SB3Bridge


class TD3Bridge(SB3Bridge):
    """Mixed into :class:`~mbb_suite.rl.batched.td3.BatchedTD3`: ``from_sb3`` is :class:`SB3Bridge`'s (the
    settings of :meth:`_sb3_settings` must agree, the envs, seeds and each model's state are taken)."""

    @staticmethod
    def _comparable(value):
        """Action noises compare by their parameters (``NormalActionNoise(mu=..., sigma=...)``)."""
        return repr(value) if isinstance(value, ActionNoise) else value

    @staticmethod
    def _sb3_settings(m) -> dict:
        if m.lr_schedule(0.0) != m.lr_schedule(1.0):
            raise NotImplementedError("learning_rate: the batched engine takes a constant, not a schedule")
        if getattr(m.replay_buffer, "optimize_memory_usage", False):
            raise NotImplementedError("optimize_memory_usage: not supported by the batched TD3 engine")
        policy_kwargs = {k: v for k, v in m.policy_kwargs.items()}
        return dict(variant=m.variant, value_model=m.value_model, learning_rate=float(m.lr_schedule(1.0)),
                    buffer_size=m.buffer_size, learning_starts=m.learning_starts, batch_size=m.batch_size, tau=m.tau,
                    gamma=m.gamma, train_freq=m.train_freq, gradient_steps=m.gradient_steps,
                    action_noise=m.action_noise, policy_delay=m.policy_delay,
                    target_policy_noise=m.target_policy_noise, target_noise_clip=m.target_noise_clip,
                    policy_kwargs=policy_kwargs)

    def load_sb3(self, k: int, model) -> None:
        """Learner k takes an SB3 TD3 model's weights (online and target), Adam moments and step counts,
        update count and action-space stream."""
        policy = model.policy
        self._load_policy(k, policy.state_dict())
        for adam, optimizer, params in ((self.actor_adam, policy.actor.optimizer, policy.actor),
                                        (self.critic_adam, policy.critic.optimizer, policy.critic)):
            prefix = "actor." if params is policy.actor else "critic."
            names = {id(p): prefix + name for name, p in params.named_parameters()}
            state = {names[id(p)]: s for p, s in optimizer.state.items() if id(p) in names and s}
            if not state:
                adam.load_row(k, None, None, 0)
                continue
            steps = {int(s["step"]) for s in state.values()}
            if set(state) != set(adam.params.names) or len(steps) != 1:
                raise NotImplementedError(f"learner {k}: the SB3 {prefix[:-1]} optimiser's tensors have different "
                                          f"Adam step counts; the batched engine keeps one per learner")
            adam.load_row(k, {n: s["exp_avg"] for n, s in state.items()},
                          {n: s["exp_avg_sq"] for n, s in state.items()}, steps.pop())
        self.action_spaces[k] = copy.deepcopy(model.action_space)
        self.n_updates = int(model._n_updates)
        self.num_timesteps = int(model.num_timesteps)

    def to_sb3(self, k: int) -> dict[str, torch.Tensor]:
        """Learner k as a state dict the SB3 path's ``TD3Policy`` (of this arm's ``MBBTD3``) loads strictly."""
        state = {name: value.clone() for name, value in self._frozen[k].items()}
        for params, prefix in ((self.actor, ""), (self.critic, ""), (self.actor_target, "actor_target."),
                               (self.critic_target, self.critic_target_prefix)):
            state.update({self._target_name(name, prefix): value for name, value in params.row(k).items()})
        return state

    def export_sb3(self, k: int, model):
        """Write learner k into the SB3 ``MBBTD3`` ``model`` of the same arm: the policy, both optimisers'
        Adam state and the counters SB3 saves; ``model.save(path)`` then writes an SB3 TD3 ``model.zip``.
        The replay buffer stays in the engine (:meth:`buffer_state`). Returns ``model``."""
        policy = model.policy
        policy.load_state_dict(self.to_sb3(k))
        for adam, optimizer, params, prefix in ((self.actor_adam, policy.actor.optimizer, policy.actor, "actor."),
                                                (self.critic_adam, policy.critic.optimizer, policy.critic, "critic.")):
            optimizer.state.clear()
            if adam.steps[k] == 0:
                continue
            named = {prefix + name: p for name, p in params.named_parameters()}
            p = adam.params
            for name, o, s, shape in zip(p.names, p.offsets, p.sizes, p.shapes):
                optimizer.state[named[name]] = {"step": torch.tensor(float(adam.steps[k]), dtype=torch.float32),
                                                "exp_avg": adam.exp_avg[k, o:o + s].reshape(shape).clone(),
                                                "exp_avg_sq": adam.exp_avg_sq[k, o:o + s].reshape(shape).clone()}
        model.num_timesteps, model._n_updates, model._episode_num = self.num_timesteps, self.n_updates, self.episode_num[k]
        model.action_space = copy.deepcopy(self.action_spaces[k])
        return model
