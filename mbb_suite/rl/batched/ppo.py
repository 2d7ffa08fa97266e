"""``BatchedPPO``: N MBB-PPO learners in lockstep in one process (the spec is in the package docstring,
:mod:`mbb_suite.rl.batched`). Read top to bottom: construction (per-learner initial weights and
random streams exactly as SB3 draws them), :meth:`BatchedPPO.collect` (one rollout of every learner),
:meth:`BatchedPPO.train_on` (GAE, the normaliser, the V^M update rule, then the PPO epochs), the
SB3 bridge (:meth:`BatchedPPO.from_sb3`, :meth:`BatchedPPO.load_sb3`, :meth:`BatchedPPO.to_sb3`).
"""

from __future__ import annotations

import functools
import math
from typing import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import FlattenExtractor

from mbb_suite.envs.vector import VectorEnv
from mbb_suite.rl.batched.bridge import SB3Bridge
from mbb_suite.rl.batched.features import BatchedFeatures
from mbb_suite.rl.batched.ghost import BatchedGhost
from mbb_suite.rl.batched.rollout import Rollout, advantages as compute_advantages, normal_kl, normal_log_prob
from mbb_suite.rl.batched.stacked import (ACTIVATIONS, BatchedAdam, FlatParams, clip_global, clip_per_tensor, layer_specs,
                                          mlp)
from mbb_suite.rl.batched.value import batched_value
from mbb_suite.rl.common import PerTensorClippedAdam
from mbb_suite.rl.ppo import VARIANTS, check_mbb_arguments

# SB3 PPO arguments the engine refuses (NotImplementedError) instead of ignoring
UNSUPPORTED = ("use_sde", "sde_sample_freq", "target_kl", "clip_range_vf", "rollout_buffer_class",
               "rollout_buffer_kwargs", "normalize_advantage", "tensorboard_log", "stats_window_size", "seed",
               "_init_setup_model")
POLICY_KWARGS = ("net_arch", "activation_fn", "ortho_init", "log_std_init", "features_extractor_class",
                 "features_extractor_kwargs", "optimizer_class", "optimizer_kwargs", "share_features_extractor",
                 "ghost_critic", "value_model")


def one_thread(method):
    """Run ``method`` with one torch intra-op thread (restored after): with more, torch splits some
    reductions by the number of rows, and a learner's numbers would depend on its batch's size."""
    @functools.wraps(method)
    def wrapper(*args, **kwargs):
        threads = torch.get_num_threads()
        if threads == 1:
            return method(*args, **kwargs)
        torch.set_num_threads(1)
        try:
            return method(*args, **kwargs)
        finally:
            torch.set_num_threads(threads)
    return wrapper


def _constant(value, name: str) -> float:
    if callable(value):
        raise NotImplementedError(f"{name}: the batched engine takes a constant, not a schedule ({value!r})")
    return float(value)


class BatchedPPO(SB3Bridge):
    """N PPO/MBB-PPO learners of one arm, trained in lockstep (the algorithm, and what is supported: the
    package docstring, :mod:`mbb_suite.rl.batched`).

    ``envs[k]`` is learner k's ``gym.Env`` (as the SB3 path builds it, e.g. monitored), reset with
    ``seed=seeds[k]`` before its first step. The keyword arguments are :class:`mbb_suite.rl.ppo.MBBPPO`'s
    (and so SB3 PPO's, with its defaults), as ``mbb_suite.experiments.cell.build_model`` passes them;
    ``initial_log_std`` (a float or one per action) replaces the initial ``log_std`` after the
    initialisation, as ``build_model`` sets it from the task. Learner k starts from the weights, and draws
    the actions and minibatches, that an SB3 ``MBBPPO`` with ``seed=seeds[k]`` would.
    """

    def __init__(self, envs: Sequence[gym.Env], seeds: Sequence[int], *, variant: str = "baseline",
                 value_model: "torch.nn.Module | Callable | None" = None, policy: str = "MlpPolicy",
                 learning_rate: float = 3e-4, n_steps: int = 2048, batch_size: int = 64, n_epochs: int = 10,
                 gamma: float = 0.99, gae_lambda: float = 0.95, clip_range: float = 0.2, ent_coef: float = 0.0,
                 vf_coef: float = 0.5, max_grad_norm: float = 0.5, kl_stop: "float | None" = None,
                 policy_loss: str = "clip", forced_reset: "bool | str" = False, policy_kwargs: "dict | None" = None,
                 initial_log_std=None, device: str = "cpu", verbose: int = 0, **unsupported):
        # --- arguments, checked as MBBPPO checks them --------------------------------------------------
        for key in unsupported:
            if key in UNSUPPORTED:
                raise NotImplementedError(f"the batched engine does not support SB3's {key!r}")
            raise TypeError(f"BatchedPPO got an unexpected keyword argument {key!r}")
        check_mbb_arguments(variant, value_model, kl_stop, policy_loss, forced_reset)
        if policy != "MlpPolicy":
            raise NotImplementedError(f"policy {policy!r}: the batched engine builds SB3's 'MlpPolicy' only")
        if device != "cpu":
            raise NotImplementedError(f"device {device!r}: the batched engine runs on the CPU")
        if len(envs) != len(seeds) or len(envs) == 0:
            raise ValueError(f"need one seed per env and at least one env, got {len(envs)} envs and {len(seeds)} seeds")
        if not (isinstance(n_steps, int) and n_steps > 1 and isinstance(batch_size, int) and batch_size > 0):
            raise ValueError(f"n_steps must be an int > 1 and batch_size an int > 0, got {n_steps!r}, {batch_size!r}")
        self.n = len(envs)
        self.envs, self.seeds = list(envs), [int(s) for s in seeds]
        self.vec = VectorEnv(self.envs)   # steps the N envs together, as each would step alone
        self.variant, self.kl_stop, self.policy_loss, self.forced_reset = variant, kl_stop, policy_loss, forced_reset
        self.learning_rate = _constant(learning_rate, "learning_rate")
        self.clip_range = _constant(clip_range, "clip_range")
        self.n_steps, self.batch_size, self.n_epochs = n_steps, batch_size, int(n_epochs)
        self.gamma, self.gae_lambda = float(gamma), float(gae_lambda)
        self.ent_coef, self.vf_coef, self.max_grad_norm = float(ent_coef), float(vf_coef), float(max_grad_norm)
        self.verbose = verbose   # the engine prints nothing; kept for the SB3 signature

        space = self.envs[0].observation_space
        self.action_space = self.envs[0].action_space
        for k, env in enumerate(self.envs):
            if not isinstance(env.observation_space, gym.spaces.Box) or not isinstance(env.action_space, gym.spaces.Box):
                raise NotImplementedError(f"env {k}: the batched engine needs Box observation and action spaces")
            if env.observation_space.shape != space.shape or env.action_space.shape != self.action_space.shape:
                raise ValueError(f"env {k}: spaces {env.observation_space.shape}/{env.action_space.shape} differ "
                                 f"from env 0's {space.shape}/{self.action_space.shape}")
        if len(space.shape) != 1 or len(self.action_space.shape) != 1:
            raise NotImplementedError("the batched engine needs flat (1-D) observations and actions")
        self.obs_dim, self.act_dim = int(space.shape[0]), int(self.action_space.shape[0])

        # --- policy settings (SB3's ActorCriticPolicy arguments) ---------------------------------------
        kw = dict(policy_kwargs or {})
        for key in kw:
            if key not in POLICY_KWARGS:
                raise NotImplementedError(f"policy_kwargs {key!r}: not supported by the batched engine")
        ghost_critic = bool(kw.pop("ghost_critic", False))
        if ghost_critic and variant == "baseline":
            raise ValueError("ghost_critic: the baseline has its own V^pi; a ghost V^pi is for the MBB variants")
        if not kw.pop("share_features_extractor", True):
            raise NotImplementedError("share_features_extractor=False: the batched engine shares the extractor")
        kw.pop("value_model", None)   # MBBPPO's own injection, given as value_model= here
        net_arch = kw.get("net_arch", dict(pi=[64, 64], vf=[64, 64]))
        if isinstance(net_arch, list):
            net_arch = dict(pi=list(net_arch), vf=list(net_arch))
        self.net_arch = {"pi": list(net_arch.get("pi", [])), "vf": list(net_arch.get("vf", []))}
        activation_fn = kw.get("activation_fn", torch.nn.Tanh)
        if activation_fn not in ACTIVATIONS:
            raise NotImplementedError(f"activation_fn {activation_fn!r}: supported {[a.__name__ for a in ACTIVATIONS]}")
        self.activation = ACTIVATIONS[activation_fn]
        optimizer_class = kw.get("optimizer_class", torch.optim.Adam)
        if optimizer_class not in (torch.optim.Adam, PerTensorClippedAdam):
            raise NotImplementedError(f"optimizer_class {optimizer_class!r}: the batched engine has Adam and "
                                      f"PerTensorClippedAdam")
        opt = dict(kw.get("optimizer_kwargs") or ({"eps": 1e-5} if optimizer_class is torch.optim.Adam else {}))
        ghost_settings = {"eps": 1e-5, "max_grad_norm": 0.5, "betas": (0.9, 0.999), **opt}   # MBBPPO._train_ghost's
        self.per_tensor_clip = opt.pop("max_grad_norm", 0.5) if optimizer_class is PerTensorClippedAdam else None
        self.adam_eps, self.adam_betas = float(opt.pop("eps", 1e-8)), tuple(opt.pop("betas", (0.9, 0.999)))
        if opt:
            raise NotImplementedError(f"optimizer_kwargs {sorted(opt)}: not supported by the batched engine")
        extractor_class = kw.get("features_extractor_class", FlattenExtractor)
        self.features = BatchedFeatures(extractor_class(space, **(kw.get("features_extractor_kwargs") or {})), self.n)
        self._init_kwargs = dict(net_arch=dict(self.net_arch), activation_fn=activation_fn,
                                 ortho_init=kw.get("ortho_init", True), log_std_init=kw.get("log_std_init", 0.0))

        # --- parameters: actor (+ V^pi critic for the baseline), stacked in one flat buffer per learner -----
        pi, vf = self.net_arch["pi"], self.net_arch["vf"]
        self.actor_layers = [f"mlp_extractor.policy_net.{2 * i}" for i in range(len(pi))] + ["action_net"]
        self.critic_layers = [f"mlp_extractor.value_net.{2 * i}" for i in range(len(vf))] + ["value_net"]
        specs = layer_specs(self.actor_layers, [self.obs_dim, *pi, self.act_dim]) + [("log_std", (self.act_dim,))]
        self.has_critic = variant == "baseline"
        if self.has_critic:
            specs += layer_specs(self.critic_layers, [self.obs_dim, *vf, 1])
        self.params = FlatParams(self.n, specs)
        self.adam = BatchedAdam(self.params, self.learning_rate, self.adam_betas, self.adam_eps)
        # V^M: stacked per learner (a network) or one callable; an -update variant trains its own copies
        self.vm = None if value_model is None else batched_value(value_model, self.n, variant.endswith("-update"))
        self.vm_trainable = variant.endswith("-update") and self.vm is not None and self.vm.params is not None
        self.vm_adam = (BatchedAdam(self.vm.params, self.learning_rate, self.adam_betas, self.adam_eps)
                        if self.vm_trainable else None)

        self.ghost = None if not ghost_critic else BatchedGhost(
            self.seeds, self.obs_dim, self.learning_rate, ghost_settings["eps"], ghost_settings["betas"],
            ghost_settings["max_grad_norm"])

        # --- per learner: SB3's initial weights and random streams for its seed ------------------------
        self.generators = [torch.Generator() for _ in range(self.n)]   # actions (torch's global stream in SB3)
        self.np_rngs = [np.random.RandomState(s) for s in self.seeds]   # minibatches (numpy's global stream)
        self._frozen: list[dict[str, torch.Tensor]] = [{} for _ in range(self.n)]   # untrained SB3 tensors
        for k, seed in enumerate(self.seeds):
            self._initialise(k, seed)
        if initial_log_std is not None:
            with torch.no_grad():
                log_std = torch.as_tensor(np.broadcast_to(np.asarray(initial_log_std, dtype=np.float32), (self.act_dim,)).copy())
                for k in range(self.n):
                    self.params.load_row(k, {**self.params.row(k), "log_std": log_std})

        # --- the lockstep state -----------------------------------------------------------------------
        self.num_timesteps, self.iterations = 0, 0
        self._last_obs = np.zeros((self.n, self.obs_dim), dtype=np.float32)
        self._last_episode_starts = np.ones(self.n, dtype=bool)
        self._ep_return, self._ep_length = [0.0] * self.n, [0] * self.n
        self._started = False
        self.n_updates = [0] * self.n
        self.epochs_stopped: list[list[int]] = [[] for _ in range(self.n)]
        self.vm_updates: list[list[bool]] = [[] for _ in range(self.n)]
        self.history: list[list[dict]] = [[] for _ in range(self.n)]

    def _initialise(self, k: int, seed: int) -> None:
        """Learner k's initial weights and action stream: an SB3 ``ActorCriticPolicy`` built after
        ``torch.manual_seed(seed)`` (as SB3's ``_setup_model`` builds it; the features extractors of the
        suite draw nothing), the stream left where SB3's global one is after that construction."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            policy = ActorCriticPolicy(self.envs[k].observation_space, self.action_space, lambda _: self.learning_rate,
                                       **self._init_kwargs)
            self.generators[k].set_state(torch.get_rng_state())
        state = policy.state_dict()
        self.params.load_row(k, {name: state[name] for name in self.params.names})
        self._frozen[k] = {name: value.clone() for name, value in state.items() if name not in self.params.names}

    # --- networks -------------------------------------------------------------------------------------
    def _mean(self, obs: torch.Tensor, tensors: dict) -> torch.Tensor:
        """Action means ``(N, M, A)`` of raw observations ``(N, M, D)``."""
        hidden = mlp(self.features(obs), tensors, self.actor_layers[:-1], self.activation, last_activation=True)
        return mlp(hidden, tensors, self.actor_layers[-1:], self.activation)

    def _values(self, obs: torch.Tensor, tensors: dict, vm_tensors: "dict | None" = None) -> torch.Tensor:
        """V^pi (baseline) or V^M of raw observations ``(N, M, D)``: ``(N, M)``."""
        if self.has_critic:
            return mlp(self.features(obs), tensors, self.critic_layers, self.activation).squeeze(-1)
        return self.vm(obs, vm_tensors)

    # --- rollout --------------------------------------------------------------------------------------
    def _reset(self, options: "dict | None" = None, seeded: bool = False) -> None:
        for k, env in enumerate(self.envs):
            if seeded:
                obs, _ = env.reset(seed=self.seeds[k])
            else:
                obs, _ = env.reset(**({"options": options} if options else {}))
            self._last_obs[k] = obs
            self._ep_return[k], self._ep_length[k] = 0.0, 0
        self._last_episode_starts = np.ones(self.n, dtype=bool)

    @one_thread
    @torch.no_grad()
    def collect(self) -> Rollout:
        """``n_steps`` env steps of every learner (SB3's ``collect_rollouts`` through a one-env
        ``DummyVecEnv``): sample ``a = mean + eps * std`` (eps from the learner's stream), step the env with
        ``a`` clipped to the action space, reset it when an episode ends (a truncation's reward gets
        ``gamma * V(final obs)``). The env is first reset with its seed (the first rollout) or, under
        ``forced_reset``, at the cut of the previous rollout (the step counter kept, or ``"fresh"``: not)."""
        n, steps, dim, act = self.n, self.n_steps, self.obs_dim, self.act_dim
        if not self._started:
            self._reset(seeded=True)
            self._started = True
        elif self.forced_reset:
            self._reset(options={"keep_step_count": self.forced_reset is True})
        observations = np.zeros((n, steps, dim), dtype=np.float32)
        actions = np.zeros((n, steps, act), dtype=np.float32)
        means = torch.zeros(n, steps, act)
        rewards = np.zeros((n, steps), dtype=np.float32)
        starts = np.zeros((n, steps), dtype=np.float32)
        episodes: list[list[dict]] = [[] for _ in range(n)]
        truncations = []   # (t, k, final observation)
        tensors = self.params.tensors()
        std = tensors["log_std"].exp().unsqueeze(1)   # (N, 1, A), as SB3's ones_like(mean) * log_std.exp()
        noise = torch.zeros(n, 1, act)
        low, high = self.action_space.low, self.action_space.high
        next_obs = np.zeros((n, dim), dtype=np.float32)
        dones = np.zeros(n, dtype=bool)
        step_reward = np.zeros(n, dtype=np.float32)
        envs, gens = self.envs, self.generators
        for t in range(steps):
            obs = self._last_obs
            mean = self._mean(torch.from_numpy(obs).unsqueeze(1), tensors)
            for k in range(n):
                noise[k].normal_(generator=gens[k])   # SB3: Normal(mean, std).rsample() on a (1, A) tensor
            action = mean + noise * std
            a = action.squeeze(1).numpy()
            observations[:, t], actions[:, t], means[:, t] = obs, a, mean.squeeze(1)
            starts[:, t] = self._last_episode_starts
            clipped = np.clip(a, low, high)
            step_obs, step_rewards, terminated, truncated, infos = self.vec.step(clipped)
            step_rewards, terminated, truncated = step_rewards.tolist(), terminated.tolist(), truncated.tolist()
            for k in range(n):
                o, r = step_obs[k], step_rewards[k]   # Python floats and bools, as env.step returns them
                step_reward[k] = r
                self._ep_return[k] += r
                self._ep_length[k] += 1
                done = terminated[k] or truncated[k]
                if done:
                    if truncated[k] and not terminated[k]:
                        truncations.append((t, k, np.asarray(o, dtype=np.float32).copy()))
                    episodes[k].append({"r": round(self._ep_return[k], 6), "l": self._ep_length[k],
                                        "event": infos[k].get("event"), "timesteps": self.num_timesteps + t + 1})
                    self._ep_return[k], self._ep_length[k] = 0.0, 0
                    o, _ = envs[k].reset()
                next_obs[k] = o
                dones[k] = done
            rewards[:, t] = step_reward
            self._last_obs = next_obs.copy()
            self._last_episode_starts = dones.copy()
        self.num_timesteps += steps
        # values and log-probabilities with the rollout's (unchanged) parameters, all steps at once
        obs_all = torch.from_numpy(observations)
        log_probs = normal_log_prob(torch.from_numpy(actions), means, torch.ones_like(means) * std).numpy()
        vm_tensors = self.vm.params.tensors() if self.vm is not None and self.vm.params is not None else None
        values = self._values(obs_all, tensors, vm_tensors).numpy().astype(np.float32)
        last_values = self._values(torch.from_numpy(self._last_obs).unsqueeze(1), tensors, vm_tensors)
        for t, k, final in truncations:   # SB3's time-limit bootstrap: r += gamma * V(final observation)
            batch = torch.zeros(n, 1, dim)
            batch[k, 0] = torch.from_numpy(final)
            v = self._values(batch, tensors, vm_tensors)[k, 0]
            rewards[k, t] = float(torch.tensor(rewards[k, t]) + self.gamma * v)
        return Rollout(observations, actions, log_probs.astype(np.float32), values, rewards, starts,
                       last_values[:, 0].numpy().astype(np.float32), self._last_episode_starts.copy(), episodes,
                       self._last_obs.copy())

    # --- advantages and the update --------------------------------------------------------------------
    @one_thread
    def train_on(self, rollout: Rollout) -> list[dict]:
        """``MBBPPO.train`` for every learner on its part of ``rollout``: the running normaliser (if any)
        takes the batch and the rollout's log-probabilities are recomputed with it; the ``-update`` rule
        (fine-tune V^M iff the batch's summed Monte-Carlo returns reach its summed V^M values); then
        :meth:`_update`. Returns (and appends to :attr:`history`) each learner's statistics."""
        advantages, returns, mc, raw = compute_advantages(rollout, self.gamma, self.gae_lambda)
        log_probs = rollout.log_probs
        if self.features.running:
            self.features.update(rollout.observations)
            with torch.no_grad():
                tensors = self.params.tensors()
                mean = self._mean(torch.from_numpy(rollout.observations), tensors)
                std = torch.ones_like(mean) * tensors["log_std"].exp().unsqueeze(1)
                log_probs = normal_log_prob(torch.from_numpy(rollout.actions), mean, std).numpy()
        if self.ghost is not None:   # MBBPPO._train_ghost: on the renormalised features, its own streams
            if rollout.last_observations is None:
                raise ValueError("a ghost V^pi needs the rollout's last_observations (the observations at the cut)")
            with torch.no_grad():
                feats = self.features(torch.from_numpy(rollout.observations))
                last = self.features(torch.from_numpy(np.asarray(rollout.last_observations, dtype=np.float32)).unsqueeze(1))
            self.ghost.train(feats, last, rollout, self.gamma, self.gae_lambda, self.n_epochs, self.batch_size)
        fires = np.zeros(self.n, dtype=bool)
        if self.variant != "baseline":
            for k in range(self.n):
                mc_sum, v_sum = mc[k].reshape(-1, 1).sum(), rollout.values[k].reshape(-1, 1).sum()
                fires[k] = self.variant.endswith("-update") and bool(mc_sum >= v_sum)
                self.vm_updates[k].append(bool(fires[k]))
        stats = self._update(rollout, log_probs, advantages, returns, fires)
        self.iterations += 1
        out = []
        for k in range(self.n):
            row = {"iteration": self.iterations, "timesteps": self.num_timesteps,
                   "episodes": rollout.episodes[k] if rollout.episodes else [], **stats[k],
                   "advantage_raw_mean": float(raw[k].mean()), "mc_return_sum": float(mc[k].sum())}
            if self.variant != "baseline":
                row["vm_updated"] = int(fires[k])
            self.history[k].append(row)
            out.append(row)
        return out

    def _update(self, r: Rollout, log_probs: np.ndarray, advantages: np.ndarray, returns: np.ndarray,
                fires: np.ndarray) -> list[dict]:
        """``MBBPPO._update`` for N learners: ``n_epochs`` passes over each learner's own permutation of its
        batch in minibatches of ``batch_size``; per minibatch the clipped (or ``pg``) policy loss plus
        ``vf_coef`` x the value loss (minus ``ent_coef`` x the entropy), SB3's global clip, the per-tensor
        clip, an Adam step. With ``kl_stop`` a learner whose minibatch KL(old || new) reaches it skips the
        rest of that epoch (its parameters and Adam state untouched), the others go on."""
        n, steps, bsz, dim, act = self.n, self.n_steps, self.batch_size, self.obs_dim, self.act_dim
        obs = torch.from_numpy(r.observations)
        columns = [obs, torch.from_numpy(r.actions)] + [torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).unsqueeze(-1)
                                                         for x in (log_probs, advantages, returns, r.values)]
        vm_live = self.vm_trainable   # otherwise the (untrained) V^M values are the rollout's
        if self.kl_stop is not None:
            with torch.no_grad():
                tensors = self.params.tensors()
                old_mean = self._mean(obs, tensors)
                columns += [old_mean, torch.ones_like(old_mean) * tensors["log_std"].exp().unsqueeze(1)]
        table = torch.cat(columns, dim=-1)   # one gather per minibatch: obs | actions | logp | adv | ret | V | old mean | old std
        width = table.shape[-1]
        table = table.reshape(n * steps, width)
        offsets = (torch.arange(n) * steps).unsqueeze(1)
        cut = np.cumsum([0, dim, act, 1, 1, 1, 1, act, act])
        pg_losses, value_losses, kls = ([[] for _ in range(n)] for _ in range(3))
        stopped = np.zeros(n, dtype=np.int64)
        fires_t = torch.from_numpy(fires)
        for _epoch in range(self.n_epochs):
            order = torch.from_numpy(np.stack([rng.permutation(steps) for rng in self.np_rngs]))
            active = np.ones(n, dtype=bool)
            for start in range(0, steps, bsz):
                idx = order[:, start:start + bsz]
                batch = table.index_select(0, (idx + offsets).reshape(-1)).view(n, idx.shape[1], width)
                ob, ac = batch[..., cut[0]:cut[1]], batch[..., cut[1]:cut[2]]
                old_log_prob, a, ret, rollout_values = (batch[..., cut[i]] for i in range(2, 6))
                tensors = self.params.tensors()
                vm_tensors = self.vm.params.tensors() if vm_live else None
                mean = self._mean(ob, tensors)
                scale = torch.ones_like(mean) * tensors["log_std"].exp().unsqueeze(1)
                log_prob = normal_log_prob(ac, mean, scale)
                if self.has_critic or vm_live:
                    values = self._values(ob, tensors, vm_tensors)
                else:
                    values = rollout_values
                if self.policy_loss == "clip":
                    ratio = torch.exp(log_prob - old_log_prob)
                    policy_loss = -torch.min(a * ratio, a * torch.clamp(ratio, 1 - self.clip_range,
                                                                        1 + self.clip_range)).mean(1)
                else:   # the reference's A2C: the plain score-function loss, no ratio
                    policy_loss = -(a * log_prob).mean(1)
                value_loss = ((ret - values) ** 2).mean(1)
                loss = policy_loss + self.vf_coef * value_loss
                if self.ent_coef:
                    entropy = (0.5 + 0.5 * math.log(2 * math.pi) + torch.log(scale)).sum(-1)
                    loss = loss - self.ent_coef * entropy.mean(1)
                pg, vl = policy_loss.tolist(), value_loss.tolist()
                for k in np.flatnonzero(active):
                    pg_losses[k].append(pg[k])
                    value_losses[k].append(vl[k])
                if self.kl_stop is not None:
                    with torch.no_grad():
                        kl = normal_kl(batch[..., cut[6]:cut[7]], batch[..., cut[7]:cut[8]], mean, scale).mean(1).tolist()
                    for k in np.flatnonzero(active):
                        kls[k].append(kl[k])
                        if kl[k] >= self.kl_stop:   # skip this epoch's remaining minibatches
                            stopped[k] += 1
                            active[k] = False
                    if not active.any():
                        break
                mask = torch.from_numpy(active.astype(np.float32))
                self.params.zero_grad()
                if vm_live:
                    self.vm.params.zero_grad()
                (loss * mask).sum().backward()
                groups = [(self.params, torch.ones(n, dtype=torch.bool))]
                if vm_live:
                    groups.append((self.vm.params, fires_t))
                clip_global(groups, self.max_grad_norm)
                if self.per_tensor_clip is not None:
                    for p, _ in groups:
                        clip_per_tensor(p, self.per_tensor_clip)
                self.adam.step(active)
                if vm_live:
                    self.vm_adam.step(active & fires)
            for k in range(n):
                self.n_updates[k] += 1
        out = []
        with torch.no_grad():
            log_std = self.params.tensors()["log_std"]
            for k in range(n):
                self.epochs_stopped[k].append(int(stopped[k]))
                row = {"policy_gradient_loss": float(np.mean(pg_losses[k])), "value_loss": float(np.mean(value_losses[k])),
                       "std": torch.exp(log_std[k]).mean().item(), "n_updates": self.n_updates[k]}
                if kls[k]:
                    row["kl"], row["epochs_kl_stopped"] = float(np.mean(kls[k])), int(stopped[k])
                out.append(row)
        return out

    # --- training -------------------------------------------------------------------------------------
    def iterate(self) -> list[dict]:
        """One iteration of every learner: :meth:`collect`, then :meth:`train_on`."""
        return self.train_on(self.collect())

    def learn(self, total_timesteps: int, callback: "Callable[[BatchedPPO], bool | None] | None" = None) -> "BatchedPPO":
        """Iterate until every learner has taken ``total_timesteps`` env steps (in all, counted from the
        start, whole rollouts as SB3's ``learn``); ``callback(self)`` after each iteration, False stops.
        A later call goes on where the last one stopped (no fresh reset; under ``forced_reset`` its first
        rollout starts with the forced reset, which SB3's ``MBBPPO.learn`` skips at the start of a call)."""
        while self.num_timesteps < total_timesteps:
            self.iterate()
            if callback is not None and callback(self) is False:
                break
        return self

    def statistics(self, k: int) -> list[dict]:
        """Learner k's per-iteration statistics (the rows :meth:`train_on` returned)."""
        return self.history[k]
