"""The seed-batched TD3 engine (``mbb_suite.rl.batched.td3``) against the SB3 path (``MBBTD3``).

* ``test_update_equals_sb3``: on the replay buffer an SB3 cell filled and the same random streams, learner
  1 of a batch of 3 ends one update (critic step, actor step, Polyak updates) with the weights and Adam
  moments ``TD3.train`` leaves, to <= 1e-5 relative (per tensor: max |difference| / max |SB3 value|),
  for TD3 and MBB-TD3 (a network V^M and the reference grid); three updates on, <= 1e-4 (Adam's
  eps = 1e-8 amplifies 1e-7 gradient differences of near-zero elements; see the test).
* ``test_independent_of_batch``: seed 0 trained alone and inside a batch of 3 gives bitwise the same
  buffer, episodes and weights.
* ``test_training_follows_sb3``: the whole loop (warm-up, exploration noise, resets, sampling) follows
  SB3's ``learn`` from the same seed: the same warm-up actions bitwise, and after 150 updates weights
  within float drift (the env amplifies 1e-7 action differences once the actor acts).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from mbb_suite.experiments import cell
from mbb_suite.rl.batched.td3 import BatchedTD3

STARTS, BATCH = 100, 32


def _sb3_model(variant="baseline", protocol="fair", seed=0, **overrides):
    cfg = cell.RunConfig(task="car", algo="td3", variant=variant, seed=seed, protocol=protocol,
                         overrides={"learning_starts": STARTS, "batch_size": BATCH, **overrides})
    spec = cell.resolve(cfg)
    return cell.build_model(spec, cell.make_env(spec))


def _relative_error(ours: dict, theirs: dict) -> float:
    return max(float((ours[n] - t).abs().max() / max(float(t.abs().max()), 1e-12)) for n, t in theirs.items())


def _adam_moments(adam, k: int, params) -> dict:
    out = {}
    for name, o, s, shape in zip(adam.params.names, adam.params.offsets, adam.params.sizes, adam.params.shapes):
        out[name + ".m"] = adam.exp_avg[k, o:o + s].reshape(shape)
        out[name + ".v"] = adam.exp_avg_sq[k, o:o + s].reshape(shape)
    return out


def _sb3_moments(optimizer, module, prefix: str) -> dict:
    out = {}
    for name, p in module.named_parameters():
        state = optimizer.state[p]
        out[prefix + name + ".m"], out[prefix + name + ".v"] = state["exp_avg"], state["exp_avg_sq"]
    return out


CASES = [("baseline", "fair"), ("vi-fixed", "fair"), ("vi-fixed", "paper")]   # paper: the reference VI grid


@pytest.mark.parametrize("variant,protocol", CASES)
def test_update_equals_sb3(variant, protocol):
    torch.set_num_threads(1)
    models = [_sb3_model(variant, protocol, seed=s, policy_delay=1) for s in (7, 3, 8)]
    for m in models:   # the warm-up: STARTS transitions in each SB3 buffer, no update yet
        m.learn(STARTS)
    engine = BatchedTD3.from_sb3(models)
    for k, m in enumerate(models):
        for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
            engine.buffers[name][k, :STARTS] = getattr(m.replay_buffer, name)[:STARTS, 0]
    engine.pos = STARTS
    sb3 = models[1]
    for k in range(3):   # learner k's streams where SB3's global ones are now (the same for the three: reseeded)
        engine.np_rngs[k].set_state(np.random.get_state())
        engine.generators[k].set_state(torch.get_rng_state())

    def errors():
        weights = _relative_error(engine.to_sb3(1), sb3.policy.state_dict())
        ours = {**_adam_moments(engine.actor_adam, 1, None), **_adam_moments(engine.critic_adam, 1, None)}
        theirs = {**_sb3_moments(sb3.actor.optimizer, sb3.actor, "actor."),
                  **_sb3_moments(sb3.critic.optimizer, sb3.critic, "critic.")}
        return weights, _relative_error(ours, theirs)

    # one update (policy_delay = 1: the critic step, the actor step and the Polyak updates all run)
    engine.train(1)
    sb3.train(gradient_steps=1, batch_size=BATCH)
    assert engine.n_updates == sb3._n_updates == 1
    assert engine.actor_adam.steps[1] == engine.critic_adam.steps[1] == 1
    assert max(errors()) <= 1e-5
    # and on: the gradients stay ~1e-7 apart (baddbmm's 1-wide head sums in another order than addmm), but
    # Adam with TD3's eps = 1e-8 turns a 1e-7 relative difference of a gradient element near 1e-8 (cancelling
    # sums) into a 1e-4 difference of its step: after a few updates some elements sit ~1e-5 apart
    engine.train(3)
    sb3.train(gradient_steps=3, batch_size=BATCH)
    assert max(errors()) <= 1e-4


@pytest.mark.parametrize("variant", ["baseline", "vi-fixed"])
def test_independent_of_batch(variant):
    def run(seeds):
        engine = BatchedTD3.from_sb3([_sb3_model(variant, seed=s) for s in seeds])
        engine.learn(STARTS + 120)
        return engine

    alone, batch = run([0]), run([0, 1, 2])
    for name in alone.buffers:
        assert np.array_equal(alone.buffers[name][0], batch.buffers[name][0]), name
    assert alone.episodes[0] == batch.episodes[0]
    a, b = alone.to_sb3(0), batch.to_sb3(0)
    assert all(torch.equal(a[n], b[n]) for n in a)
    assert not torch.equal(batch.to_sb3(1)["actor.mu.0.weight"], a["actor.mu.0.weight"])   # another learner


def test_training_follows_sb3():
    torch.set_num_threads(1)
    steps = STARTS + 150
    sb3 = _sb3_model("baseline", seed=3)
    sb3.learn(steps)
    engine = BatchedTD3.from_sb3([_sb3_model("baseline", seed=s) for s in (3, 4)])
    engine.learn(steps)
    assert engine.n_updates == sb3._n_updates == 150
    assert engine.episode_num[0] == sb3._episode_num
    # the warm-up actions (the action space's stream + numpy's noise) bitwise, the env's answers too
    assert np.array_equal(engine.buffers["actions"][0, :STARTS], sb3.replay_buffer.actions[:STARTS, 0])
    assert np.array_equal(engine.buffers["observations"][0, :STARTS + 1], sb3.replay_buffer.observations[:STARTS + 1, 0])
    assert np.abs(engine.buffers["actions"][0, :steps] - sb3.replay_buffer.actions[:steps, 0]).max() < 1e-4
    assert _relative_error(engine.to_sb3(0), sb3.policy.state_dict()) < 1e-3


@pytest.mark.parametrize("variant", ["baseline", "vi-fixed"])
def test_export_sb3_is_an_sb3_td3_model(tmp_path, variant):
    """A learner saved through its SB3 model loads with ``TD3.load`` (the baseline) / ``MBBTD3.load``
    (as the SB3 path's own MBB-TD3 cells) and acts as the engine's actor."""
    from stable_baselines3 import TD3

    from mbb_suite.rl import MBBTD3

    engine = BatchedTD3.from_sb3([_sb3_model(variant, seed=s) for s in (1, 2)])
    engine.learn(STARTS + 20)
    model = engine.export_sb3(1, _sb3_model(variant, seed=2))
    model.save(tmp_path / "model.zip")
    loaded = (TD3 if variant == "baseline" else MBBTD3).load(tmp_path / "model.zip", device="cpu")
    obs = engine.buffers["observations"][1, :5]
    with torch.no_grad():
        ours = engine._act(torch.from_numpy(engine.buffers["observations"][:, :5]), engine.actor.tensors())[1].numpy()
    theirs, _ = loaded.predict(obs, deterministic=True)
    assert np.allclose(ours, theirs, atol=1e-6)
    assert loaded.num_timesteps == STARTS + 20 and loaded._n_updates == 20


def test_buffer_state_round_trips():
    engine = BatchedTD3.from_sb3([_sb3_model(seed=s) for s in (1, 2)])
    engine.learn(STARTS + 10)
    states = [engine.buffer_state(k) for k in range(2)]
    other = BatchedTD3.from_sb3([_sb3_model(seed=s) for s in (1, 2)])
    for k in range(2):
        other.load_buffer_state(k, states[k])
    other.load_sb3(0, engine.export_sb3(0, _sb3_model(seed=1)))
    other.load_sb3(1, engine.export_sb3(1, _sb3_model(seed=2)))
    assert other.pos == engine.pos and other.num_timesteps == engine.num_timesteps
    for k in range(2):   # the streams continue where they were
        assert engine.np_rngs[k].randint(1 << 30) == other.np_rngs[k].randint(1 << 30)
        assert torch.equal(torch.randn(3, generator=engine.generators[k]), torch.randn(3, generator=other.generators[k]))
        assert np.array_equal(engine.action_spaces[k].sample(), other.action_spaces[k].sample())


def test_refuses_what_it_does_not_support():
    model = _sb3_model()
    with pytest.raises(NotImplementedError, match="train_freq"):
        BatchedTD3([model.env.envs[0]], [0], train_freq=4)
    with pytest.raises(NotImplementedError, match="device"):
        BatchedTD3([model.env.envs[0]], [0], device="cuda")
    with pytest.raises(NotImplementedError, match="optimize_memory_usage"):
        BatchedTD3([model.env.envs[0]], [0], optimize_memory_usage=True)
    with pytest.raises(ValueError, match="needs a value_model"):
        BatchedTD3([model.env.envs[0]], [0], variant="vi-fixed")


def test_a_batch_is_one_arm():
    """Models whose settings differ (here the exploration noise) are refused, naming the setting."""
    from stable_baselines3.common.noise import NormalActionNoise

    a, b = _sb3_model(seed=0), _sb3_model(seed=1)
    b.action_noise = NormalActionNoise(np.zeros(2), 0.3 * np.ones(2))
    with pytest.raises(ValueError, match="action_noise"):
        BatchedTD3.from_sb3([a, b])
    BatchedTD3.from_sb3([a, _sb3_model(seed=1)])   # the same noise parameters: one arm
