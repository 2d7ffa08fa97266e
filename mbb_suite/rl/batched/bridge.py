"""The bridge between :class:`~mbb_suite.rl.batched.BatchedPPO` and the SB3 path: a batch of SB3 ``MBBPPO``
models (:meth:`SB3Bridge.from_sb3`), one model's state into learner k (:meth:`SB3Bridge.load_sb3`) and
learner k back out as the state dict the SB3 policy loads (:meth:`SB3Bridge.to_sb3`)."""

from __future__ import annotations

import copy
from typing import Sequence

import torch

from mbb_suite.rl.batched.stacked import BatchedAdam


class SB3Bridge:
    """Mixed into :class:`~mbb_suite.rl.batched.BatchedPPO` (and, through ``TD3Bridge``, ``BatchedTD3``)."""

    @staticmethod
    def _comparable(value):
        """The form in which two models' settings are compared (the value itself)."""
        return value

    @classmethod
    def from_sb3(cls, models: Sequence, initialise: bool = True) -> "SB3Bridge":
        """A batch of the SB3 ``MBBPPO`` models ``models`` (one arm, e.g. from ``build_model``, one env
        each): their settings (which must agree), their envs (the monitored env inside each model's
        ``DummyVecEnv``) and seeds, and (``initialise``) each model's weights, normaliser, V^M and Adam
        state (:meth:`load_sb3`)."""
        for k, m in enumerate(models):
            if m.env is None or m.env.num_envs != 1:
                raise NotImplementedError(f"model {k}: the batched engine takes models with exactly one env")
            if getattr(m, "batch_hooks", None):
                raise NotImplementedError(f"model {k} has batch_hooks (the gradient probe): train it with SB3")
        settings = [cls._sb3_settings(m) for m in models]
        for k, s in enumerate(settings):
            diff = sorted(key for key in s if key != "value_model"   # one copy per learner, from one file
                          and cls._comparable(s[key]) != cls._comparable(settings[0][key]))
            if diff:
                raise ValueError(f"model {k} differs from model 0 in {diff}: one batch trains one arm")
        engine = cls([m.env.envs[0] for m in models], [m.seed for m in models], **settings[0])
        if initialise:
            for k, m in enumerate(models):
                engine.load_sb3(k, m)
        return engine

    @staticmethod
    def _sb3_settings(m) -> dict:
        clip_range = m.clip_range(1.0)
        if m.clip_range(0.0) != clip_range:
            raise NotImplementedError("clip_range: the batched engine takes a constant, not a schedule")
        policy_kwargs = {k: v for k, v in m.policy_kwargs.items() if k not in ("value_model",)}
        return dict(variant=m.variant, value_model=m.value_model, learning_rate=m.learning_rate, n_steps=m.n_steps,
                    batch_size=m.batch_size, n_epochs=m.n_epochs, gamma=m.gamma, gae_lambda=m.gae_lambda,
                    clip_range=clip_range, ent_coef=m.ent_coef, vf_coef=m.vf_coef, max_grad_norm=m.max_grad_norm,
                    kl_stop=m.kl_stop, policy_loss=m.policy_loss, forced_reset=m.forced_reset,
                    policy_kwargs=policy_kwargs)

    def load_sb3(self, k: int, model) -> None:
        """Learner k takes an SB3 model's (or policy's) weights, normaliser state, V^M weights and Adam
        moments and step counts. Its random streams stay its own (seeded by ``seeds[k]``)."""
        policy = getattr(model, "policy", model)
        state = policy.state_dict()
        self.params.load_row(k, {name: state[name] for name in self.params.names})
        self._frozen[k] = {name: state[name].clone() for name in self._frozen[k]}
        self.features.load(k, policy.features_extractor)
        vm = getattr(policy, "value_model", None)
        if self.vm is not None and self.vm.params is not None:
            self.vm.load(k, vm)
        names = {id(p): name for name, p in policy.named_parameters()}
        opt_state = policy.optimizer.state
        self._load_adam(self.adam, k, opt_state, names, "")
        if self.vm_adam is not None:
            self._load_adam(self.vm_adam, k, opt_state, names, "value_model.")
        if self.ghost is not None:
            self.ghost.params.load_row(k, {name: state[name] for name in self.ghost.params.names})
            ghost_state = getattr(model, "ghost_optimizer", None)
            self._load_adam(self.ghost.adam, k, ghost_state.state if ghost_state else {}, names, "")
            if getattr(model, "_ghost_rng", None) is not None:   # the ghost's minibatch stream, as far as it got
                self.ghost.rngs[k] = copy.deepcopy(model._ghost_rng)

    def _load_adam(self, adam: BatchedAdam, k: int, opt_state, names: dict, prefix: str) -> None:
        by_name = {names[id(p)]: s for p, s in opt_state.items() if id(p) in names}
        if prefix:   # V^M tensors: the optimiser names them value_model.<its state-dict name>
            wanted = {name: prefix + self.vm._sb3_name(name) for name in adam.params.names}
        else:
            wanted = {name: name for name in adam.params.names}
        present = [w for w in wanted.values() if w in by_name and by_name[w]]
        if not present:
            adam.load_row(k, None, None, 0)
            return
        if len(present) != len(wanted) or len({float(by_name[w]["step"]) for w in present}) != 1:
            raise NotImplementedError(f"learner {k}: the SB3 optimiser's tensors {prefix or 'policy'} have "
                                      f"different Adam step counts; the batched engine keeps one per learner")
        adam.load_row(k, {n: by_name[w]["exp_avg"] for n, w in wanted.items()},
                      {n: by_name[w]["exp_avg_sq"] for n, w in wanted.items()}, int(by_name[present[0]]["step"]))

    def to_sb3(self, k: int) -> dict[str, torch.Tensor]:
        """Learner k as a state dict that the SB3 path's policy (``MBBPPO.policy`` of this arm) loads with
        ``load_state_dict`` (strict): its trained tensors, the normaliser's buffers under each extractor
        name SB3 registers, V^M (trained or as given) and the SB3 tensors it never trains."""
        state = dict(self._frozen[k])
        state.update(self.params.row(k))
        for prefix in ("features_extractor.", "pi_features_extractor.", "vf_features_extractor."):
            state.update({prefix + name: value for name, value in self.features.state_dict(k).items()})
        if self.vm is not None:
            state.update({"value_model." + name: value for name, value in self.vm.state_dict(k).items()})
        if self.ghost is not None:
            state.update(self.ghost.state_dict(k))
        return state

    def export_sb3(self, k: int, model):
        """Write learner k into the SB3 ``MBBPPO`` ``model`` of the same arm (e.g. a fresh ``build_model``
        of its cell): the policy (:meth:`to_sb3`), the optimiser's Adam moments and step counts, and the
        counters SB3 saves (``num_timesteps``, ``_n_updates``, ``epochs_stopped``, ``vm_updates``), so that
        ``model.save(path)`` writes the learner as an SB3 ``model.zip`` a later SB3 run can resume from.
        Returns ``model``."""
        policy = model.policy
        policy.load_state_dict(self.to_sb3(k))
        named = dict(policy.named_parameters())
        optimizer = policy.optimizer
        optimizer.state.clear()
        groups = [(self.adam, lambda name: name)]
        if self.vm_adam is not None:
            groups.append((self.vm_adam, lambda name: "value_model." + self.vm._sb3_name(name)))
        for adam, sb3_name in groups:
            if adam.steps[k] == 0:
                continue   # never stepped: torch's Adam has no state for it either
            p = adam.params
            for name, o, s, shape in zip(p.names, p.offsets, p.sizes, p.shapes):
                optimizer.state[named[sb3_name(name)]] = {
                    "step": torch.tensor(float(adam.steps[k]), dtype=torch.float32),
                    "exp_avg": adam.exp_avg[k, o:o + s].reshape(shape).clone(),
                    "exp_avg_sq": adam.exp_avg_sq[k, o:o + s].reshape(shape).clone()}
        model.num_timesteps, model._n_updates = self.num_timesteps, self.n_updates[k]
        model.epochs_stopped = list(self.epochs_stopped[k])
        model.vm_updates = list(self.vm_updates[k])
        return model
