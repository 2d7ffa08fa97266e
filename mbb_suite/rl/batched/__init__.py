"""A seed-batched PPO engine (docs/design.md D11): N learners of one arm in lockstep in one process.

:class:`BatchedPPO` trains N cells that share task, variant, protocol options and network shapes and
differ in their seed: N envs (the SB3 path's own ``gym.Env`` objects), every trainable tensor of a
learner in one row of a flat ``(N, P)`` buffer (networks applied with ``baddbmm`` on a leading
learner axis), and per learner everything SB3 keeps per model. The algorithm, per iteration:

1. **Rollout** (:meth:`BatchedPPO.collect`): ``n_steps`` steps of every env. Learner k's actions are
   ``mean + eps * std`` with ``eps`` from its own ``torch.Generator``, left where SB3's global stream is
   after building the policy with ``torch.manual_seed(seed_k)``; its env is reset with ``seed_k`` first,
   after an episode's end (a truncation's reward gets ``gamma V(final obs)``, SB3's time-limit bootstrap;
   the suite's PPO envs end every episode as terminated) and, under ``forced_reset``, at the previous
   rollout's cut (``MBBPPO.collect_rollouts``). Values (V^pi or V^M) and log-probabilities are computed
   after the rollout for all steps at once, with the rollout's parameters.
2. **Advantages** (``MBBRolloutBuffer``): SB3's GAE(lambda) in float32, Monte-Carlo returns, the
   per-learner batch standardisation.
3. **Normaliser**: a running mean/std (``RunningNormFeatures``, the ``paper`` protocol's baseline and
   grid-V^M input) takes learner k's batch; the rollout's log-probabilities are recomputed with it.
   An MBB learner with a ghost V^pi (``ghost_critic=True``, :mod:`.ghost`) then fits it to the batch on
   its own streams (its advantages in ``engine.ghost.raw_advantages``); the policy's steps do not change.
4. **Update rule**: an ``-update`` learner fine-tunes its own V^M copy this iteration iff its summed
   Monte-Carlo returns reach its summed V^M values (D8).
5. **Update** (``MBBPPO._update``): ``n_epochs`` x minibatches of learner k's own permutation (from a
   ``numpy.random.RandomState(seed_k)``, SB3's global numpy stream); clipped (``policy_loss="clip"``)
   or A2C (``"pg"``) loss + ``vf_coef`` x value loss; SB3's global clip, ``PerTensorClippedAdam``'s
   per-tensor clip and Adam, per learner; ``kl_stop``: a learner whose minibatch KL(old || new) reaches
   the threshold skips its epoch's remaining minibatches (masked: the others go on).

A learner's numbers do not depend on the other learners of its batch (``tests/test_batched.py``:
bitwise alone = in a batch of 3 = of 10; the engine computes on one torch thread, as the runner does,
since with more torch splits some reductions by their number of rows), and its update equals ``MBBPPO._update`` on the same rollout
and minibatch order (weights to <= 1e-5 relative, in practice ~1e-7).

Supported (as :class:`mbb_suite.rl.ppo.MBBPPO` with the SB3 arguments ``build_model`` passes):

* variants ``baseline`` (V^pi critic), ``vi-fixed``, ``vi-update``, ``mpc-fixed``, ``mpc-update``;
* V^M: a network (``MLPValue`` / its ``.pt`` artifact, optionally ``ClippedValue``, the ``vm_clip``
  option), stacked per learner and trainable; any other callable (a ``GridValue``, ``vm_source =
  reference-grid``) evaluated on all rows at once, never trained;
* features extractors ``FlattenExtractor``, ``TaskScaledFeatures`` (``fair``), ``StandardisedFeatures``
  and ``RunningNormFeatures`` (``paper``'s ``per-arm``);
* ``kl_stop``, ``policy_loss`` ``clip``/``pg``, ``forced_reset`` False/True/``"fresh"``, ``vf_coef``,
  ``ent_coef``, ``gamma``, ``gae_lambda``, ``n_steps``, ``batch_size`` (a partial last minibatch too),
  ``n_epochs``, constant ``learning_rate`` and ``clip_range``, SB3's global ``max_grad_norm``,
  ``optimizer_class`` ``Adam`` or ``PerTensorClippedAdam`` (``eps``, ``betas``, ``max_grad_norm``),
  ``net_arch`` (any pi/vf widths), ``activation_fn`` Tanh/ReLU, ``ortho_init``, ``log_std_init``;
* the ghost V^pi of the MBB variants (``ghost_critic=True``: the cells that replay or snapshot for fig5).

Refused with ``NotImplementedError`` naming the option: ``batch_hooks`` (the gradient probe of fig6:
``from_sb3`` refuses a model that has them; those cells train with SB3),
learning-rate / clip-range schedules, ``use_sde``, ``target_kl``, ``clip_range_vf``, other rollout
buffers, ``share_features_extractor=False``, other extractors, optimisers, activations or policies,
non-Box or non-flat spaces, a device other than the CPU, and an ``-update`` variant whose V^M is a
callable with parameters other than a network V^M. The engine writes no cell folder yet: learner k's
statistics are :meth:`BatchedPPO.statistics`, its weights :meth:`BatchedPPO.to_sb3` (a state dict the
SB3 policy loads); :meth:`BatchedPPO.export_sb3` writes it, with its Adam state and counters, into its
cell's SB3 model, whose ``save`` then writes an SB3 ``model.zip`` that SB3 loads and resumes from.

Usage (N cells of one arm, as the runner builds them; ``cell`` is ``mbb_suite.experiments.cell``)::

    models = [cell.build_model(spec, cell.make_env(spec)) for spec in specs]   # seeds differ
    engine = BatchedPPO.from_sb3(models)          # their envs, seeds, settings and initial weights
    engine.learn(total_timesteps)                 # every learner takes total_timesteps env steps
    rows = engine.statistics(k)                   # learner k's per-iteration statistics
    engine.export_sb3(k, models[k]).save(path)    # learner k as an SB3 model.zip
"""

from mbb_suite.rl.batched.ppo import BatchedPPO, Rollout

__all__ = ["BatchedPPO", "Rollout"]
