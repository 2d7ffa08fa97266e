"""A seed-batched TD3 / MBB-TD3 engine (docs/design.md D11): N learners of one arm in lockstep in one process.

:class:`BatchedTD3` trains N cells that share task, variant, protocol options and network shapes and
differ in their seed, as :class:`~mbb_suite.rl.batched.BatchedPPO` does for PPO: N envs, every
trainable tensor of a learner in one row of a flat ``(N, P)`` buffer (actor, twin critics, and their
Polyak targets), networks applied with ``baddbmm`` on a leading learner axis, and per learner what SB3
keeps per model. The algorithm (SB3's ``TD3.learn`` with ``train_freq = 1`` step), per env step:

1. **Act** (``OffPolicyAlgorithm._sample_action``): before ``learning_starts`` a uniform action from
   learner k's own copy of the action space (seeded with ``seed_k``, as ``set_random_seed`` seeds
   SB3's), after it the actor's ``tanh`` output; both taken to ``[-1, 1]`` and given the exploration
   noise ``NormalActionNoise`` draws from numpy's global stream (here learner k's
   ``RandomState(seed_k)``), clipped to ``[-1, 1]``. The env steps the action unscaled to its bounds.
2. **Store** (``ReplayBuffer.add``): learner k's own buffer, ``(N, buffer_size, ...)`` float32
   arrays (allocated lazily by numpy). A done step stores the episode's final observation as its next
   observation; a truncation (``truncated and not terminated``) is stored as a timeout, so the target
   bootstraps it (``done * (1 - timeout)``). An ended episode is reset (``seed_k`` at the first reset).
3. **Train** (``TD3.train``), once ``num_timesteps > learning_starts``, ``gradient_steps`` times:
   learner k samples ``batch_size`` indices from its buffer with its numpy stream
   (``ReplayBuffer.sample``'s two ``randint`` calls); the target action noise ``N(0, target_policy_noise)``
   (clamped to ``target_noise_clip``) comes from learner k's ``torch.Generator``, left where SB3's global
   stream is after building the policy under ``torch.manual_seed(seed_k)``. Targets::

       baseline:  y = r + (1 - d) gamma min_i Q'_i(s', clamp(mu'(s') + noise, -1, 1))
       MBB-TD3:   y = r + (1 - d) gamma V^M(s')            (mbb_suite.rl.td3.ModelValueTarget)

   the critics' loss ``sum_i mse(Q_i(s, a), y)`` and an Adam step (per learner, ``BatchedAdam``); every
   ``policy_delay`` updates the actor's loss ``-mean Q_0(s, mu(s))`` (gradients of the actor only: the
   critics' are never read by SB3 either, its next critic step zeroes them), an Adam step, and the
   Polyak updates ``target = (1 - tau) target + tau online`` of actor and critics (SB3's
   ``polyak_update``; MBB-TD3's shadow critic targets, which nothing reads, included).

A learner's numbers do not depend on the other learners of its batch (``tests/test_batched_td3.py``:
bitwise alone = inside a batch of 3; one torch thread, as the PPO engine), and one update equals SB3's
``TD3.train`` on the same buffer and streams (weights to <= 1e-5 relative).

Supported: ``MlpPolicy`` with ``net_arch`` (a list, or ``dict(pi=, qf=)``), ReLU/Tanh,
``n_critics``, the features extractors of :mod:`.features` that hold no running state
(``FlattenExtractor``, ``TaskScaledFeatures`` -- TD3's under every protocol -- ``StandardisedFeatures``),
Adam (``eps``, ``betas``), a constant learning rate, ``train_freq`` of one step, any ``gradient_steps``
>= 1, ``NormalActionNoise`` or none, a V^M network or callable (:mod:`.value`, frozen). Refused with
``NotImplementedError`` naming the setting: schedules, other action noises, replay buffer classes,
``optimize_memory_usage``, n-step returns, SDE, a device other than the CPU.

Usage, as the PPO engine (``cell`` is ``mbb_suite.experiments.cell``)::

    models = [cell.build_model(spec, cell.make_env(spec)) for spec in specs]   # TD3 cells, seeds differ
    engine = BatchedTD3.from_sb3(models)
    engine.learn(total_timesteps)
    engine.export_sb3(k, models[k]).save(path)      # learner k as an SB3 TD3 model.zip
"""

from __future__ import annotations

import copy
from typing import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.td3.policies import TD3Policy

from mbb_suite.rl.batched.features import BatchedFeatures
from mbb_suite.rl.batched.ppo import one_thread
from mbb_suite.rl.batched.td3_bridge import TD3Bridge
from mbb_suite.rl.batched.stacked import ACTIVATIONS, BatchedAdam, FlatParams, layer_specs, mlp
from mbb_suite.rl.common import StandardisedFeatures, TaskScaledFeatures
from mbb_suite.rl.td3 import VARIANTS

UNSUPPORTED = ("replay_buffer_class", "replay_buffer_kwargs", "optimize_memory_usage", "n_steps", "use_sde",
               "sde_sample_freq", "use_sde_at_warmup", "tensorboard_log", "stats_window_size", "seed",
               "_init_setup_model", "support_multi_env")
POLICY_KWARGS = ("net_arch", "activation_fn", "features_extractor_class", "features_extractor_kwargs",
                 "optimizer_class", "optimizer_kwargs", "n_critics", "share_features_extractor", "normalize_images")
EXTRACTORS = (FlattenExtractor, TaskScaledFeatures, StandardisedFeatures)
BUFFER_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def _train_freq(value) -> None:
    frequency, unit = (value.frequency, getattr(value.unit, "value", value.unit)) if hasattr(value, "frequency") else (
        (value, "step") if isinstance(value, int) else tuple(value))
    if int(frequency) != 1 or unit != "step":
        raise NotImplementedError(f"train_freq {value!r}: the batched TD3 engine trains after every step (1, 'step')")


class BatchedTD3(TD3Bridge):
    """N TD3 / MBB-TD3 learners of one arm in lockstep (the algorithm: the module docstring).

    ``envs[k]`` is learner k's ``gym.Env`` (monitored, as the SB3 path builds it), reset with
    ``seed=seeds[k]`` before its first step. The keyword arguments are :class:`mbb_suite.rl.td3.MBBTD3`'s
    (SB3 TD3's, with its defaults), as ``mbb_suite.experiments.cell.build_model`` passes them."""

    def __init__(self, envs: Sequence[gym.Env], seeds: Sequence[int], *, variant: str = "baseline",
                 value_model: "torch.nn.Module | Callable | None" = None, policy: str = "MlpPolicy",
                 learning_rate: float = 1e-3, buffer_size: int = 1_000_000, learning_starts: int = 100,
                 batch_size: int = 256, tau: float = 0.005, gamma: float = 0.99, train_freq=1,
                 gradient_steps: int = 1, action_noise=None, policy_delay: int = 2, target_policy_noise: float = 0.2,
                 target_noise_clip: float = 0.5, policy_kwargs: "dict | None" = None, device: str = "cpu",
                 verbose: int = 0, **unsupported):
        for key in unsupported:
            if key in UNSUPPORTED:
                raise NotImplementedError(f"the batched TD3 engine does not support SB3's {key!r}")
            raise TypeError(f"BatchedTD3 got an unexpected keyword argument {key!r}")
        if variant not in VARIANTS:
            raise ValueError(f"unknown TD3 variant {variant!r}, expected one of {VARIANTS}")
        if (variant == "baseline") != (value_model is None):
            raise ValueError(f"variant {variant!r} {'takes no' if variant == 'baseline' else 'needs a'} value_model")
        if policy != "MlpPolicy":
            raise NotImplementedError(f"policy {policy!r}: the batched TD3 engine builds SB3's 'MlpPolicy' only")
        if device != "cpu":
            raise NotImplementedError(f"device {device!r}: the batched engine runs on the CPU")
        if callable(learning_rate):
            raise NotImplementedError("learning_rate: the batched engine takes a constant, not a schedule")
        _train_freq(train_freq)
        if not (isinstance(gradient_steps, int) and gradient_steps >= 1):
            raise NotImplementedError(f"gradient_steps {gradient_steps!r}: the batched TD3 engine takes an int >= 1")
        if action_noise is not None and type(action_noise) is not NormalActionNoise:
            raise NotImplementedError(f"action_noise {type(action_noise).__name__}: the batched TD3 engine has "
                                      f"NormalActionNoise or none")
        if len(envs) != len(seeds) or len(envs) == 0:
            raise ValueError(f"need one seed per env and at least one env, got {len(envs)} envs and {len(seeds)} seeds")
        for name, value in (("buffer_size", buffer_size), ("batch_size", batch_size), ("policy_delay", policy_delay)):
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        self.n, self.envs, self.seeds = len(envs), list(envs), [int(s) for s in seeds]
        self.variant, self.learning_rate = variant, float(learning_rate)
        self.buffer_size, self.learning_starts, self.batch_size = buffer_size, int(learning_starts), batch_size
        self.tau, self.gamma, self.gradient_steps, self.policy_delay = float(tau), float(gamma), gradient_steps, policy_delay
        self.target_policy_noise, self.target_noise_clip = float(target_policy_noise), float(target_noise_clip)
        self.noise = None if action_noise is None else (np.asarray(action_noise._mu), np.asarray(action_noise._sigma),
                                                        getattr(action_noise, "_dtype", np.float32))
        self.verbose = verbose

        obs_space, act_space = self.envs[0].observation_space, self.envs[0].action_space
        for k, env in enumerate(self.envs):
            if not isinstance(env.observation_space, gym.spaces.Box) or not isinstance(env.action_space, gym.spaces.Box):
                raise NotImplementedError(f"env {k}: the batched engine needs Box observation and action spaces")
            if env.observation_space.shape != obs_space.shape or env.action_space.shape != act_space.shape:
                raise ValueError(f"env {k}: spaces differ from env 0's")
        if len(obs_space.shape) != 1 or len(act_space.shape) != 1:
            raise NotImplementedError("the batched engine needs flat (1-D) observations and actions")
        self.observation_space, self.action_space = obs_space, act_space
        self.obs_dim, self.act_dim = int(obs_space.shape[0]), int(act_space.shape[0])
        self.low, self.high = act_space.low, act_space.high

        kw = dict(policy_kwargs or {})
        for key in kw:
            if key not in POLICY_KWARGS:
                raise NotImplementedError(f"policy_kwargs {key!r}: not supported by the batched TD3 engine")
        net_arch = kw.get("net_arch", [400, 300])
        pi, qf = (net_arch.get("pi", []), net_arch.get("qf", [])) if isinstance(net_arch, dict) else (net_arch, net_arch)
        activation_fn = kw.get("activation_fn", torch.nn.ReLU)
        if activation_fn not in ACTIVATIONS:
            raise NotImplementedError(f"activation_fn {activation_fn!r}: supported {[a.__name__ for a in ACTIVATIONS]}")
        self.activation = ACTIVATIONS[activation_fn]
        if kw.get("optimizer_class", torch.optim.Adam) is not torch.optim.Adam:
            raise NotImplementedError(f"optimizer_class {kw['optimizer_class']!r}: the batched TD3 engine has Adam")
        opt = dict(kw.get("optimizer_kwargs") or {})
        eps, betas = float(opt.pop("eps", 1e-8)), tuple(opt.pop("betas", (0.9, 0.999)))
        if opt:
            raise NotImplementedError(f"optimizer_kwargs {sorted(opt)}: not supported by the batched TD3 engine")
        extractor_class = kw.get("features_extractor_class", FlattenExtractor)
        if extractor_class not in EXTRACTORS:
            raise NotImplementedError(f"features extractor {extractor_class.__name__}: the batched TD3 engine has "
                                      f"{', '.join(c.__name__ for c in EXTRACTORS)}")
        self.features = BatchedFeatures(extractor_class(obs_space, **(kw.get("features_extractor_kwargs") or {})), self.n)
        self.n_critics = int(kw.get("n_critics", 2))
        self._policy_kwargs = kw   # TD3Policy's own arguments, to build each learner's initial weights

        # --- parameters: the actor, the twin critics and their targets, one flat row per learner ----------
        self.actor_layers = [f"actor.mu.{2 * i}" for i in range(len(pi) + 1)]
        self.critic_layers = [[f"critic.qf{q}.{2 * i}" for i in range(len(qf) + 1)] for q in range(self.n_critics)]
        critic_specs = []
        for q in range(self.n_critics):
            critic_specs += layer_specs(self.critic_layers[q], [self.obs_dim + self.act_dim, *qf, 1])
        actor_specs = layer_specs(self.actor_layers, [self.obs_dim, *pi, self.act_dim])
        self.actor, self.critic = FlatParams(self.n, actor_specs), FlatParams(self.n, critic_specs)
        self.actor_target, self.critic_target = FlatParams(self.n, actor_specs), FlatParams(self.n, critic_specs)
        self.actor_adam = BatchedAdam(self.actor, self.learning_rate, betas, eps)
        self.critic_adam = BatchedAdam(self.critic, self.learning_rate, betas, eps)
        self.critic_target_prefix = "critic_target." if variant == "baseline" else "critic_target.shadow."
        self.value_model = value_model

        # --- per learner: SB3's initial weights and random streams for its seed ---------------------------
        self.generators = [torch.Generator() for _ in range(self.n)]     # target noise (torch's global stream)
        self.np_rngs = [np.random.RandomState(s) for s in self.seeds]    # action noise, sampling (numpy's)
        self.action_spaces = []                                          # warm-up actions (the space's own)
        self._frozen: list[dict[str, torch.Tensor]] = [{} for _ in range(self.n)]
        for k, seed in enumerate(self.seeds):
            self._initialise(k, seed)

        # --- the replay buffers and the lockstep state ---------------------------------------------------
        self.pos, self.full = 0, False
        self.buffers = self._empty_buffers()
        self.num_timesteps, self.n_updates, self.episode_num = 0, 0, [0] * self.n
        self._last_obs = np.zeros((self.n, self.obs_dim), dtype=np.float32)
        self._started = False
        self.episodes: list[list[dict]] = [[] for _ in range(self.n)]   # finished since the caller last took them
        self.losses: list[dict] = []

    def _empty_buffers(self) -> dict[str, np.ndarray]:
        n, size = self.n, self.buffer_size
        return {"observations": np.zeros((n, size, self.obs_dim), np.float32),
                "next_observations": np.zeros((n, size, self.obs_dim), np.float32),
                "actions": np.zeros((n, size, self.act_dim), np.float32),
                "rewards": np.zeros((n, size), np.float32), "dones": np.zeros((n, size), np.float32),
                "timeouts": np.zeros((n, size), np.float32)}

    def _initialise(self, k: int, seed: int) -> None:
        """Learner k's initial weights and streams: an SB3 ``TD3Policy`` built after ``torch.manual_seed(seed)``
        (SB3's ``_setup_model``), the torch stream left where the global one is after it; the action space
        seeded with ``seed``."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            policy = TD3Policy(self.observation_space, self.action_space, lambda _: self.learning_rate,
                               **self._policy_kwargs)
            self.generators[k].set_state(torch.get_rng_state())
        space = copy.deepcopy(self.action_space)
        space.seed(seed)
        self.action_spaces.append(space)
        state = policy.state_dict()
        if self.critic_target_prefix != "critic_target.":   # MBB-TD3: the targets live in the shadow copy
            state = {name.replace("critic_target.", self.critic_target_prefix, 1): value for name, value in state.items()}
            if isinstance(self.value_model, torch.nn.Module):
                state.update({"value_model." + name: value for name, value in self.value_model.state_dict().items()})
        self._load_policy(k, state)

    def _load_policy(self, k: int, state: dict) -> None:
        """Learner k's tensors from a state dict named as this arm's SB3 policy names them."""
        groups = ((self.actor, ""), (self.critic, ""), (self.actor_target, "actor_target."),
                  (self.critic_target, self.critic_target_prefix))
        trained = set()
        for params, prefix in groups:
            params.load_row(k, {name: state[self._target_name(name, prefix)] for name in params.names})
            trained |= {self._target_name(name, prefix) for name in params.names}
        self._frozen[k] = {name: value.clone() for name, value in state.items() if name not in trained}

    @staticmethod
    def _target_name(name: str, prefix: str) -> str:
        """The SB3 state-dict name of a tensor (``actor.mu.0.weight``) in a target network (``prefix``)."""
        return name if not prefix else prefix + name.split(".", 1)[1]

    # --- networks --------------------------------------------------------------------------------------
    def _mlp(self, x: torch.Tensor, tensors: dict, layers: list[str]) -> torch.Tensor:
        """``x (N, M, in)`` through stacked layers: the hidden ones with ``baddbmm`` on the learner axis, the
        output layer per learner with ``F.linear`` on its ``(M, hidden)`` slice, SB3's own call. (The
        hidden layers' ``baddbmm`` is bitwise ``F.linear``'s at these shapes, a narrow output layer's is
        not; with TD3's Adam ``eps = 1e-8`` a 1e-8 difference of a near-zero gradient element would become
        a 1e-4 difference of its step, so the output layer takes SB3's kernel.)"""
        hidden = mlp(x, tensors, layers[:-1], self.activation, last_activation=True)
        w, b = tensors[f"{layers[-1]}.weight"], tensors[f"{layers[-1]}.bias"]
        return torch.stack([F.linear(hidden[k], w[k], b[k]) for k in range(self.n)])

    def _act(self, obs: torch.Tensor, tensors: dict) -> torch.Tensor:
        """The actor's actions ``(N, M, A)`` in [-1, 1] of raw observations ``(N, M, D)``."""
        return torch.tanh(self._mlp(self.features(obs), tensors, self.actor_layers))

    def _q(self, obs: torch.Tensor, actions: torch.Tensor, tensors: dict, critics=None) -> list[torch.Tensor]:
        """``Q_i(obs, actions)`` ``(N, M, 1)`` of the critics ``critics`` (all by default)."""
        x = torch.cat([self.features(obs), actions], dim=-1)
        return [self._mlp(x, tensors, self.critic_layers[q]) for q in (range(self.n_critics) if critics is None else critics)]

    @torch.no_grad()
    def _vm(self, obs: torch.Tensor) -> torch.Tensor:
        """V^M ``(N, M, 1)`` of raw observations: the frozen V^M object itself on each learner's ``(M, D)``
        rows, as ``ModelValueTarget`` calls it (bitwise SB3's target)."""
        return torch.stack([torch.as_tensor(self.value_model(obs[k]), dtype=torch.float32).reshape(-1, 1)
                            for k in range(self.n)])

    # --- acting and storing ----------------------------------------------------------------------------
    def _reset(self, k: int, seeded: bool) -> np.ndarray:
        obs, _ = self.envs[k].reset(seed=self.seeds[k]) if seeded else self.envs[k].reset()
        return obs

    def _unscale(self, a):
        return self.low + (0.5 * (a + 1.0) * (self.high - self.low))

    def _scale(self, a):
        return 2.0 * ((a - self.low) / (self.high - self.low)) - 1.0

    @torch.no_grad()
    def _sample_actions(self) -> np.ndarray:
        """``(N, A)`` buffer actions in [-1, 1] (``_sample_action``'s ``scaled_action``)."""
        if self.num_timesteps < self.learning_starts:
            unscaled = np.stack([space.sample() for space in self.action_spaces])
        else:
            obs = torch.from_numpy(self._last_obs).unsqueeze(1)
            unscaled = self._unscale(self._act(obs, self.actor.tensors()).squeeze(1).numpy())
        scaled = self._scale(unscaled)
        if self.noise is None:
            return scaled
        mu, sigma, dtype = self.noise   # NormalActionNoise: np.random.normal(mu, sigma).astype(dtype)
        return np.stack([np.clip(scaled[k:k + 1] + self.np_rngs[k].normal(mu, sigma).astype(dtype), -1, 1)[0]
                         for k in range(self.n)])

    def step(self) -> None:
        """One env step of every learner (:meth:`collect_step`), then ``gradient_steps`` updates once
        ``num_timesteps > learning_starts`` (``TD3.learn`` with ``train_freq = 1``)."""
        self.collect_step()
        if self.num_timesteps > self.learning_starts:
            self.train(self.gradient_steps)

    @one_thread
    def collect_step(self) -> None:
        """One env step of every learner: act, store, reset ended episodes (appended to ``episodes[k]``)."""
        if not self._started:
            for k in range(self.n):
                self._last_obs[k] = self._reset(k, seeded=True)
            self._started = True
        buffer_actions = self._sample_actions()
        actions = self._unscale(buffer_actions)
        b, pos = self.buffers, self.pos
        for k, env in enumerate(self.envs):
            obs, reward, terminated, truncated, info = env.step(actions[k])
            b["observations"][k, pos] = self._last_obs[k]
            b["actions"][k, pos] = buffer_actions[k]
            b["rewards"][k, pos] = reward
            b["dones"][k, pos] = terminated or truncated
            b["timeouts"][k, pos] = truncated and not terminated
            b["next_observations"][k, pos] = obs
            if terminated or truncated:
                episode = dict(info.get("episode") or {})
                self.episodes[k].append({"r": episode.get("r"), "l": episode.get("l"), "event": info.get("event"),
                                         "is_success": info.get("is_success"),
                                         "timesteps": self.num_timesteps + 1})
                self.episode_num[k] += 1
                obs = self._reset(k, seeded=False)
            self._last_obs[k] = obs
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full, self.pos = True, 0
        self.num_timesteps += 1

    # --- the update ------------------------------------------------------------------------------------
    def _sample(self) -> tuple[torch.Tensor, ...]:
        """Each learner's minibatch from its own buffer and numpy stream (``ReplayBuffer.sample``):
        ``(obs, actions, next_obs, dones, rewards)``, ``(N, B, ...)``."""
        upper = self.buffer_size if self.full else self.pos
        rows = np.empty((self.n, self.batch_size), dtype=np.int64)
        for k, rng in enumerate(self.np_rngs):
            rows[k] = rng.randint(0, upper, size=self.batch_size)
            rng.randint(0, high=1, size=(self.batch_size,))   # the buffer's env index (one env)
        learner = np.arange(self.n)[:, None]
        b = self.buffers
        dones = b["dones"][learner, rows] * (1 - b["timeouts"][learner, rows])
        return tuple(torch.from_numpy(np.ascontiguousarray(x)) for x in (
            b["observations"][learner, rows], b["actions"][learner, rows], b["next_observations"][learner, rows],
            dones[..., None], b["rewards"][learner, rows][..., None]))

    @one_thread
    def train(self, gradient_steps: int) -> None:
        """``gradient_steps`` TD3 updates of every learner (``TD3.train``, the module docstring)."""
        for _ in range(gradient_steps):
            self.n_updates += 1
            obs, actions, next_obs, dones, rewards = self._sample()
            with torch.no_grad():
                noise = torch.empty(self.n, self.batch_size, self.act_dim)
                for k, gen in enumerate(self.generators):
                    noise[k].normal_(0, self.target_policy_noise, generator=gen)
                noise = noise.clamp(-self.target_noise_clip, self.target_noise_clip)
                if self.value_model is None:
                    next_actions = (self._act(next_obs, self.actor_target.tensors()) + noise).clamp(-1, 1)
                    next_q = torch.cat(self._q(next_obs, next_actions, self.critic_target.tensors()), dim=-1)
                    next_q, _ = torch.min(next_q, dim=-1, keepdim=True)
                else:   # ModelValueTarget: V^M(s') for every target critic, whatever the action
                    next_q = self._vm(next_obs)
                target = rewards + (1 - dones) * self.gamma * next_q
            critic = self.critic.tensors()
            current = self._q(obs, actions, critic)
            loss = sum(((q - target) ** 2).mean(dim=(1, 2)) for q in current)   # (N,): each learner's mse sum
            self.critic.zero_grad()
            loss.sum().backward()
            self.critic_adam.step()
            record = {"critic_loss": loss.detach().numpy().copy()}
            if self.n_updates % self.policy_delay == 0:
                actor = self.actor.tensors()
                q0 = self._q(obs, self._act(obs, actor), self.critic.tensors(), critics=[0])[0]
                actor_loss = -q0.mean(dim=(1, 2))
                (grad,) = torch.autograd.grad(actor_loss.sum(), self.actor.data)
                self.actor.data.grad.copy_(grad)
                self.actor_adam.step()
                with torch.no_grad():
                    for online, target_params in ((self.critic, self.critic_target), (self.actor, self.actor_target)):
                        torch.mul(target_params.data.data, 1 - self.tau, out=target_params.data.data)
                        torch.add(target_params.data.data, online.data.data, alpha=self.tau, out=target_params.data.data)
                record["actor_loss"] = actor_loss.detach().numpy().copy()
            self.losses.append(record)
            del self.losses[:-100]

    def learn(self, total_timesteps: int, callback: "Callable[[BatchedTD3], bool | None] | None" = None) -> "BatchedTD3":
        """Step until every learner has taken ``total_timesteps`` env steps (``callback(engine)`` after each
        step; returning False stops)."""
        while self.num_timesteps < total_timesteps:
            self.step()
            if callback is not None and callback(self) is False:
                break
        return self

    # --- resuming --------------------------------------------------------------------------------------
    def buffer_state(self, k: int) -> dict[str, np.ndarray]:
        """Learner k's replay buffer (the filled part) and random streams as plain arrays (no pickles), for a
        checkpoint; :meth:`load_buffer_state` takes it back."""
        filled = self.buffer_size if self.full else self.pos
        state = {name: self.buffers[name][k, :filled].copy() for name in BUFFER_FIELDS}
        kind, keys, pos, has_gauss, cached = self.np_rngs[k].get_state()
        state.update(pos=np.int64(self.pos), full=np.bool_(self.full), timesteps=np.int64(self.num_timesteps),
                     np_keys=keys, np_pos=np.int64(pos), np_gauss=np.array([has_gauss, cached], dtype=np.float64),
                     torch_state=self.generators[k].get_state().numpy(),
                     space_state=np.frombuffer(repr(self.action_spaces[k].np_random.bit_generator.state).encode(),
                                               dtype=np.uint8))
        return state

    def load_buffer_state(self, k: int, state: dict) -> None:
        """Learner k's buffer and streams from :meth:`buffer_state` (every learner of a batch at the same steps)."""
        import ast

        filled = len(state["rewards"])
        for name in BUFFER_FIELDS:
            self.buffers[name][k, :filled] = state[name]
        self.pos, self.full = int(state["pos"]), bool(state["full"])
        gauss = state["np_gauss"]
        self.np_rngs[k].set_state(("MT19937", state["np_keys"], int(state["np_pos"]), int(gauss[0]), float(gauss[1])))
        self.generators[k].set_state(torch.from_numpy(np.array(state["torch_state"], dtype=np.uint8)))
        self.action_spaces[k].np_random.bit_generator.state = ast.literal_eval(bytes(state["space_state"]).decode())
