"""The seed-batched PPO engine (``mbb_suite.rl.batched``) against the SB3 path (``MBBPPO``).

* ``test_update_equals_sb3``: on the rollout an SB3 cell collected and the same minibatch order, learner
  1 of a batch of 3 ends its update with the weights ``MBBPPO.train`` leaves, to <= 1e-5 relative (per
  tensor: max |difference| / max |SB3 weight|), for two iterations in a row (so Adam's state is
  compared too), per protocol and option. Not bitwise: ``baddbmm`` on a learner axis and SB3's
  ``addmm`` sum in other orders; the differences are ~1e-7.
* ``test_independent_of_batch``: learner seed 0 trained alone, in a batch of 3 and of 10 gives bitwise
  the same statistics and weights (every operation keeps a learner's rows apart and none of them
  depends on the number of rows it is done on, checked here on this torch build).
* ``test_training_follows_sb3``: whole iterations (rollout + update) follow SB3's ``learn`` from the
  same seed: the same initial weights, actions, env resets and minibatches.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from stable_baselines3.common.utils import obs_as_tensor

from mbb_suite.rl.batched import BatchedPPO, Rollout
from mbb_suite.rl.batched.stacked import BatchedAdam, FlatParams, clip_per_tensor
from mbb_suite.rl.common import PerTensorClippedAdam, initial_log_std

N_STEPS = 128
# SB3 warns about a partial last minibatch (one case has one on purpose)
pytestmark = pytest.mark.filterwarnings("ignore:You have specified a mini-batch size:UserWarning")


def _sb3_model(variant="baseline", protocol="fair", options=None, seed=0, time_limit=None, ghost=False, **overrides):
    """The SB3 model of a car cell, as the runner builds it (``mbb_suite.experiments.cell``);
    ``time_limit``: its env truncates episodes after that many steps (SB3's time-limit bootstrap);
    ``ghost``: it fits a ghost V^pi."""
    from gymnasium.wrappers import TimeLimit
    from stable_baselines3.common.monitor import Monitor

    from mbb_suite import envs
    from mbb_suite.experiments import cell

    cfg = cell.RunConfig(task="car", variant=variant, protocol=protocol, protocol_options=dict(options or {}),
                         seed=seed, ghost_critic=True if ghost else None, overrides={"n_steps": N_STEPS, **overrides})
    new_api = hasattr(cell, "resolve")   # the resolved-spec API, else the earlier one
    spec = cell.resolve(cfg) if new_api else None
    task = spec.task if new_api else cfg.load_task()
    if time_limit is None:
        env = cell.make_env(spec) if new_api else cell._make_env(task, seed)
    else:
        env = Monitor(TimeLimit(envs.make(task), max_episode_steps=time_limit), info_keywords=("event",))
        env.reset(seed=seed)
        env.action_space.seed(seed)
    return cell.build_model(spec, env) if new_api else cell.build_model(cfg, task, env)


def _relative_error(ours: dict, theirs: dict) -> float:
    return max(float((ours[n] - t).abs().max() / max(float(t.abs().max()), 1e-12)) for n, t in theirs.items())


def _snapshot(model) -> dict:
    """The raw rollout in ``model``'s buffer (before ``train`` touches it) and the cut's value and dones."""
    buf = model.rollout_buffer
    with torch.no_grad():
        last = model.policy.predict_values(obs_as_tensor(model._last_obs, model.device)).numpy().ravel()
    return {"observations": buf.observations[:, 0].copy(), "actions": buf.actions[:, 0].copy(),
            "log_probs": buf.log_probs[:, 0].copy(), "values": buf.values[:, 0].copy(),
            "rewards": buf.rewards[:, 0].copy(), "episode_starts": buf.episode_starts[:, 0].copy(),
            "last_values": np.float32(last[0]), "last_dones": np.bool_(model._last_episode_starts[0]),
            "last_observations": np.asarray(model._last_obs[0], dtype=np.float32).copy()}


def _stack(parts: list[dict]) -> Rollout:
    return Rollout(**{key: np.stack([p[key] for p in parts]) for key in parts[0]}, episodes=[[] for _ in parts])


def _other(part: dict, seed: int) -> dict:
    """Another learner's rollout: the same shapes, other numbers."""
    rng = np.random.default_rng(seed)
    out = {key: value.copy() for key, value in part.items()}
    for key in ("observations", "actions", "rewards", "values"):
        out[key] = (out[key] + rng.normal(0, 0.1, out[key].shape) * (1 + np.abs(out[key]))).astype(np.float32)
    return out


UPDATE_CASES = {
    "fair-baseline": ("baseline", "fair", {}, {}),
    "fair-vi-update": ("vi-update", "fair", {}, {}),                 # V^M fine-tuned (rule forced to fire once)
    "fair-vi-fixed-pg": ("vi-fixed", "fair", {"policy_loss": "pg"}, {}),
    "fair-vi-update-clipped": ("vi-update", "fair", {"vm_clip": "returns"}, {"batch_size": 48}),  # partial minibatch
    "paper-baseline": ("baseline", "paper", {}, {}),                 # running normaliser, vf_coef 1, kl_stop 0.5
    "paper-vi-fixed": ("vi-fixed", "paper", {}, {}),                 # the reference network, its standardisation
    "paper-baseline-kl_stop": ("baseline", "paper", {"kl_stop": 0.002}, {}),   # the KL stop cuts epochs
    "paper-vi-fixed-grid": ("vi-fixed", "paper", {"vm_source": "reference-grid"}, {}),   # a grid V^M
    "paper-vi-update-ghost": ("vi-update", "paper", {"kl_stop": 0.002}, {"ghost": True}),  # + the ghost V^pi
    "fair-baseline-entropy": ("baseline", "fair", {}, {"ent_coef": 0.01}),
    "sb3-defaults": ("baseline", None, {}, {}),   # MBBPPO as SB3 builds it: Adam, the global clip 0.5, no scaling
}


def _case_model(case: str, seed: int):
    variant, protocol, options, overrides = UPDATE_CASES[case]
    if protocol is not None:
        return _sb3_model(variant, protocol, options, seed=seed, **overrides)
    from stable_baselines3.common.monitor import Monitor

    from mbb_suite import envs
    from mbb_suite.rl.ppo import MBBPPO

    env = Monitor(envs.make("car"))
    return MBBPPO("MlpPolicy", env, n_steps=N_STEPS, batch_size=64, seed=seed, device="cpu")


@pytest.mark.parametrize("case", list(UPDATE_CASES))
def test_update_equals_sb3(case):
    variant, protocol, options, overrides = UPDATE_CASES[case]
    seeds = (7, 3, 11)   # learner 1 is the SB3 cell's seed 3
    reference = _case_model(case, seed=3)
    engine = BatchedPPO.from_sb3([_case_model(case, seed=s) for s in seeds])
    assert _relative_error(engine.to_sb3(1), reference.policy.state_dict()) == 0.0   # the same initial weights
    _, callback = reference._setup_learn(2 * N_STEPS, callback=None)
    for iteration in range(2):
        reference.collect_rollouts(reference.env, callback, reference.rollout_buffer, reference.n_steps)
        if variant.endswith("-update") and iteration == 0:   # make the update rule fire: a large return
            buf = reference.rollout_buffer
            buf.rewards[-1] += 1e5
            last = torch.as_tensor(_snapshot(reference)["last_values"]).reshape(1)
            buf.compute_returns_and_advantage(last, np.asarray(reference._last_episode_starts))
        part = _snapshot(reference)
        order_seed = 1000 + iteration
        np.random.seed(order_seed)   # SB3's minibatch order: numpy's global stream
        reference.train()
        engine.np_rngs[1] = np.random.RandomState(order_seed)
        stats = engine.train_on(_stack([_other(part, 1), part, _other(part, 2)]))[1]
        err = _relative_error(engine.to_sb3(1), reference.policy.state_dict())
        assert err <= 1e-5, f"{case}, iteration {iteration}: weights differ by {err:.2e} (relative)"
        if engine.ghost is not None:   # the ghost's advantages of the batch (figures 5 and 6 read them)
            np.testing.assert_allclose(engine.ghost.raw_advantages[1], reference.rollout_buffer.ghost_raw_advantages[:, 0],
                                       rtol=1e-5, atol=1e-5)
        logged = reference.logger.name_to_value
        assert stats["policy_gradient_loss"] == pytest.approx(logged["train/policy_gradient_loss"], rel=1e-4, abs=1e-6)
        assert stats["value_loss"] == pytest.approx(logged["train/value_loss"], rel=1e-4)
        assert stats["n_updates"] == reference._n_updates
        if reference.kl_stop is not None:
            assert stats["kl"] == pytest.approx(logged["train/kl"], rel=1e-4)
            assert engine.epochs_stopped[1] == reference.epochs_stopped
        if variant != "baseline":
            assert engine.vm_updates[1] == reference.vm_updates
    if variant.endswith("-update"):
        assert reference.vm_updates[0], "the test meant V^M to be fine-tuned in the first iteration"
    if options.get("kl_stop"):
        assert sum(reference.epochs_stopped) > 0, "the test meant the KL stop to cut epochs"


def _engine(seeds, variant, protocol, options=None, **overrides) -> BatchedPPO:
    """A batch built by the plain constructor (SB3's settings for the arm, the cell's envs)."""
    from mbb_suite import envs, task as task_lib
    from stable_baselines3.common.monitor import Monitor

    settings = BatchedPPO._sb3_settings(_sb3_model(variant, protocol, options, **overrides))
    task = task_lib.load("car")
    return BatchedPPO([Monitor(envs.make(task), info_keywords=("event",)) for _ in seeds], seeds,
                      initial_log_std=initial_log_std(task), **settings)


@pytest.mark.parametrize("variant,protocol,options,ghost", [
    ("baseline", "paper", {"kl_stop": 0.002}, False),   # running normaliser, forced resets, the masked KL stop
    ("vi-update", "fair", {}, True),                    # a trained V^M copy per learner, a ghost V^pi
])
def test_independent_of_batch(variant, protocol, options, ghost):
    iterations = 3
    runs = {}
    for n in (1, 3, 10):
        engine = _engine(list(range(n)), variant, protocol, options, ghost=ghost)
        for _ in range(iterations):
            engine.iterate()
        runs[n] = engine
    alone = runs[1]
    for n in (3, 10):
        assert runs[n].statistics(0) == alone.statistics(0), f"learner 0's statistics differ alone and among {n}"
        ours, theirs = runs[n].to_sb3(0), alone.to_sb3(0)
        assert all(torch.equal(ours[k], theirs[k]) for k in theirs), f"learner 0's weights differ alone and among {n}"
        if ghost:
            assert np.array_equal(runs[n].ghost.raw_advantages[0], alone.ghost.raw_advantages[0])
    # the batch really was mixed: other learners saw other episodes and (with the KL stop) other cut epochs
    assert runs[3].statistics(1) != runs[3].statistics(0)
    if options.get("kl_stop"):
        assert len({tuple(s) for s in runs[10].epochs_stopped}) > 1


def test_independent_of_batch_whatever_the_threads():
    """The engine computes on one torch thread whatever the caller set (with two, torch splits some
    reductions by their number of rows), and restores the caller's setting."""
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        runs = {}
        for n in (1, 3):
            engine = _engine(list(range(n)), "baseline", "paper")
            engine.iterate()
            engine.iterate()
            runs[n] = engine
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)
    assert runs[3].statistics(0) == runs[1].statistics(0)


@pytest.mark.parametrize("variant,protocol,options,time_limit", [
    ("baseline", "fair", {}, None),
    ("vi-fixed", "paper", {"forced_reset": "fresh"}, None),
    ("baseline", "fair", {}, 40),    # truncated episodes: r + gamma V^pi(final obs)
    ("vi-update", "fair", {}, 40),   # ... and r + gamma V^M(final obs)
])
def test_training_follows_sb3(variant, protocol, options, time_limit):
    iterations = 2
    engine = BatchedPPO.from_sb3([_sb3_model(variant, protocol, options, seed=s, time_limit=time_limit) for s in (5, 2)])
    reference = _sb3_model(variant, protocol, options, seed=2, time_limit=time_limit)
    logged = []
    train = reference.train

    def logging_train():
        train()
        logged.append(dict(reference.logger.name_to_value))

    reference.train = logging_train
    reference.learn(iterations * N_STEPS)
    engine.learn(iterations * N_STEPS)
    assert engine.num_timesteps == reference.num_timesteps
    err = _relative_error(engine.to_sb3(1), reference.policy.state_dict())
    assert err <= 1e-4, f"weights after {iterations} iterations differ by {err:.2e} (relative)"
    for ours, theirs in zip(engine.statistics(1), logged):
        assert ours["policy_gradient_loss"] == pytest.approx(theirs["train/policy_gradient_loss"], rel=1e-3, abs=1e-5)
    episodes = [e for row in engine.statistics(1) for e in row["episodes"]]
    assert [(e["r"], e["l"]) for e in episodes] == [(e["r"], e["l"]) for e in reference.ep_info_buffer]
    if time_limit:
        assert sum(e["l"] == time_limit for e in episodes) >= 2, "the test meant episodes to be truncated"


def test_to_sb3_loads_into_the_sb3_policy():
    model = _sb3_model("vi-update", "fair", seed=4)
    engine = BatchedPPO.from_sb3([_sb3_model("vi-update", "fair", seed=s) for s in (4, 5)])
    engine.iterate()
    model.policy.load_state_dict(engine.to_sb3(0))   # strict: every SB3 tensor, nothing else
    obs = torch.as_tensor(engine._last_obs)
    with torch.no_grad():
        ours = engine._mean(obs.unsqueeze(1), engine.params.tensors())[0]
        theirs = model.policy.get_distribution(obs[:1]).distribution.mean
        v_ours = engine.vm(obs.unsqueeze(1))[0]
        v_theirs = model.policy.predict_values(obs[:1])[:, 0]
    torch.testing.assert_close(ours, theirs, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(v_ours, v_theirs, rtol=1e-6, atol=1e-5)


def test_export_sb3_saves_a_model_zip_sb3_resumes(tmp_path):
    """A learner written into its cell's SB3 model and saved as ``model.zip``: SB3 loads it, and one more
    iteration of that SB3 model from there (the same rollout and minibatches) is the learner's."""
    from mbb_suite.rl.ppo import MBBPPO

    options = {"kl_stop": 0.002}
    engine = BatchedPPO.from_sb3([_sb3_model("vi-update", "fair", options, seed=s) for s in (8, 9)])
    engine.iterate()
    model = engine.export_sb3(1, _sb3_model("vi-update", "fair", options, seed=9))
    model.save(tmp_path / "model.zip")
    loaded = MBBPPO.load(tmp_path / "model.zip", device="cpu")
    assert _relative_error(engine.to_sb3(1), loaded.policy.state_dict()) == 0.0
    assert loaded.num_timesteps == N_STEPS and loaded.epochs_stopped == engine.epochs_stopped[1]
    assert MBBPPO.saved_kl_stops(tmp_path / "model.zip") == engine.epochs_stopped[1]
    # the exported optimiser state continues the learner's training exactly as the engine does
    reference = engine.export_sb3(1, _sb3_model("vi-update", "fair", options, seed=9))
    _, callback = reference._setup_learn(N_STEPS, callback=None)
    reference.collect_rollouts(reference.env, callback, reference.rollout_buffer, reference.n_steps)
    part = _snapshot(reference)
    np.random.seed(5)
    reference.train()
    engine.np_rngs[1] = np.random.RandomState(5)
    engine.train_on(_stack([_other(part, 1), part]))
    assert _relative_error(engine.to_sb3(1), reference.policy.state_dict()) <= 1e-5


def test_batched_adam_and_clipping_are_sb3s():
    """One learner's rows of the flat buffer step exactly as ``PerTensorClippedAdam`` steps its tensors;
    a masked learner is left as it was."""
    torch.manual_seed(0)
    tensors = [torch.randn(5, 3), torch.randn(4)]
    params = FlatParams(2, [("a", (5, 3)), ("b", (4,))])
    for k in range(2):
        params.load_row(k, {"a": tensors[0], "b": tensors[1]})
    adam = BatchedAdam(params, lr=1e-2, eps=1e-5)
    reference = [t.clone().requires_grad_(True) for t in tensors]
    optimiser = PerTensorClippedAdam(reference, lr=1e-2, eps=1e-5, max_grad_norm=0.5)
    for step in range(5):
        grads = [torch.randn(5, 3) * 3, torch.randn(4) * 0.1]
        for p, g in zip(reference, grads):
            p.grad = g.clone()
        optimiser.step()
        params.zero_grad()
        params.data.grad[0] = torch.cat([g.reshape(-1) for g in grads])
        params.data.grad[1] = torch.randn(params.size)
        clip_per_tensor(params, 0.5)
        adam.step(np.array([True, step == 0]))
    row = params.row(0)
    assert torch.equal(row["a"], reference[0].detach()) and torch.equal(row["b"], reference[1].detach())
    assert adam.steps.tolist() == [5, 1]


def test_refuses_what_it_does_not_support():
    settings = BatchedPPO._sb3_settings(_sb3_model("vi-fixed", "fair"))
    from mbb_suite import envs

    env = [envs.make("car")]
    with pytest.raises(ValueError, match="ghost_critic"):
        BatchedPPO(env, [0], **{**settings, "variant": "baseline", "value_model": None,
                                "policy_kwargs": {**settings["policy_kwargs"], "ghost_critic": True}})
    with pytest.raises(NotImplementedError, match="learning_rate"):
        BatchedPPO(env, [0], **{**settings, "learning_rate": lambda progress: 3e-4 * progress})
    with pytest.raises(NotImplementedError, match="target_kl"):
        BatchedPPO(env, [0], **settings, target_kl=0.01)
    with pytest.raises(TypeError, match="bogus"):
        BatchedPPO(env, [0], **settings, bogus=1)
    with pytest.raises(ValueError, match="needs a value_model"):
        BatchedPPO(env, [0], **{**settings, "value_model": None})
    with pytest.raises(ValueError, match="forced_reset"):
        BatchedPPO(env, [0], **{**settings, "forced_reset": 1})
    with pytest.raises(NotImplementedError, match="optimizer_kwargs"):
        BatchedPPO(env, [0], **{**settings, "policy_kwargs": {**settings["policy_kwargs"],
                                                              "optimizer_kwargs": {"weight_decay": 0.1}}})
    assert math.isinf(settings["max_grad_norm"])   # build_model's: the per-tensor clip is the optimiser's


def test_engine_benchmark_reports_the_ratio(monkeypatch):
    """``python -m mbb_suite.bench --only engine`` at a tiny budget: its report's structure (no timing asserts)."""
    from mbb_suite import bench
    from mbb_suite.bench import engine as engine_bench

    cell = engine_bench._sb3_cell
    monkeypatch.setattr(engine_bench, "ENGINE_LEARNERS", 2)
    monkeypatch.setattr(engine_bench, "_sb3_cell", lambda variant, seed, algo="ppo", **kw: cell(
        variant, seed, algo, **({"n_steps": 64} if algo == "ppo" else {"batch_size": 16}), **kw))
    for name, value in (("TD3_LEARNERS", 2), ("TD3_STEPS", 8), ("TD3_STARTS", 32)):
        monkeypatch.setattr(engine_bench, name, value)
    assert "engine" in bench.BENCHMARKS
    out = bench.BENCHMARKS["engine"].fn(bench.Options(repeats=1))
    assert out["td3_throughput_ratio"] == min(arm["ratio"] for arm in out["td3"]["arms"].values()) > 0
    assert set(out["td3"]["arms"]) == {"vi-fixed", "baseline"} and out["td3"]["learners"] == 2
    assert all(arm["update_gflops"] > 0 and arm["matmul_gflops"] > 0 for arm in out["td3"]["arms"].values())
    assert set(out["arms"]) == {"vi-fixed", "baseline"}
    assert out["ppo_throughput_ratio"] == min(arm["ratio"] for arm in out["arms"].values()) > 0
    assert out["arms"]["baseline"]["n_steps"] == 64 and out["learners"] == 2
