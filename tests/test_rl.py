"""MBB inside SB3: the advantages, the update rule and the TD3 target are what the paper says."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.wrappers import TimeLimit
from stable_baselines3 import PPO
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback

import mbb_suite  # noqa: F401
from mbb_suite.rl import MBBPPO, MBBTD3, PerTensorClippedAdam
from mbb_suite.value.mlp import MLPValue

torch.set_num_threads(1)
PPO_KW = dict(n_steps=256, batch_size=64, n_epochs=2, learning_rate=3e-4, gamma=0.998, clip_range=0.2,
              ent_coef=0.0, device="cpu", seed=0)


def _env(limit=15):
    # A short TimeLimit forces truncations, so SB3's time-limit bootstrap is exercised too.
    return TimeLimit(gym.make("MBB/Quadrotor-v0"), max_episode_steps=limit)


class _Recorder(BaseCallback):
    """Copies what the env returned at every step, before SB3 adds any bootstrap to the rewards."""

    def _on_rollout_start(self):
        self.rewards, self.dones, self.infos, self.obs = [], [], [], []

    def _on_step(self):
        self.obs.append(self.locals["obs_tensor"].numpy().copy())
        self.rewards.append(self.locals["rewards"].copy())
        self.dones.append(self.locals["dones"].copy())
        self.infos.append(dict(self.locals["infos"][0]))
        return True

    def _on_rollout_end(self):
        self.last_obs = self.locals["new_obs"].copy()


def _collect(model, seed=123):
    _, callback = model._setup_learn(model.n_steps, callback=_Recorder())
    callback.on_training_start(locals(), globals())
    torch.manual_seed(seed)
    model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
    return callback.callbacks[0] if hasattr(callback, "callbacks") else callback


class _CriticOf(torch.nn.Module):
    """SB3's own critic of a PPO policy, as a value module."""

    def __init__(self, policy):
        super().__init__()
        object.__setattr__(self, "policy", policy)

    def forward(self, obs):
        return self.policy.predict_values(obs)


def test_buffer_with_sb3_critic_reproduces_sb3_exactly():
    lam = 0.95
    sb3 = PPO("MlpPolicy", _env(), gae_lambda=lam, **PPO_KW)
    mbb = MBBPPO("MlpPolicy", _env(), variant="vi-fixed", value_model=_CriticOf(sb3.policy), gae_lambda=lam,
                 **PPO_KW)
    actor = {k: v for k, v in sb3.policy.state_dict().items() if "value_net" not in k and "mlp_extractor.value" not in k}
    mbb.policy.load_state_dict(actor, strict=False)
    _collect(sb3)
    _collect(mbb)
    a, b = sb3.rollout_buffer, mbb.rollout_buffer
    assert b.episode_starts.sum() > 3                      # episodes ended inside the rollout
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.rewards, b.rewards)     # incl. time-limit bootstraps from the same critic
    np.testing.assert_array_equal(a.values, b.values)
    np.testing.assert_array_equal(a.advantages, b.raw_advantages)
    np.testing.assert_array_equal(a.returns, b.returns)
    standardised = (b.raw_advantages - b.raw_advantages.mean()) / (b.raw_advantages.std() + 1e-8)
    np.testing.assert_allclose(b.advantages, standardised, rtol=1e-6)


def test_lambda_one_gives_mc_return_minus_vm():
    vm = MLPValue(14)
    with torch.no_grad():
        vm.net[-1].bias.fill_(50.0)   # V^M far from 0, so a missing bootstrap would show
    model = MBBPPO("MlpPolicy", _env(), variant="vi-fixed", value_model=vm, gae_lambda=1.0, **PPO_KW)
    rec = _collect(model)
    gamma, n = model.gamma, model.n_steps
    v = lambda o: vm.predict(np.asarray(o, dtype=np.float32).reshape(1, -1))[0]  # noqa: E731
    # Independent Monte-Carlo returns: to the episode end, bootstrapped with V^M at truncations and the cut.
    returns = np.zeros(n)
    following = v(rec.last_obs)
    truncations = 0
    for t in reversed(range(n)):
        r, done, info = float(rec.rewards[t][0]), bool(rec.dones[t][0]), rec.infos[t]
        if done:
            truncated = info.get("TimeLimit.truncated", False)
            truncations += truncated
            following = v(info["terminal_observation"]) if truncated else 0.0
        returns[t] = r + gamma * following
        following = returns[t]
    expected = returns - np.array([v(o) for o in rec.obs])
    assert truncations > 3
    np.testing.assert_allclose(model.rollout_buffer.raw_advantages[:, 0], expected, rtol=1e-4, atol=1e-2)
    np.testing.assert_allclose(model.rollout_buffer.mc_returns[:, 0], returns, rtol=1e-4, atol=1e-2)


def test_fixed_variant_never_changes_vm():
    vm = MLPValue(14)
    before = [p.detach().clone() for p in vm.parameters()]
    model = MBBPPO("MlpPolicy", gym.make("MBB/Quadrotor-v0"), variant="vi-fixed", value_model=vm, **PPO_KW)
    policy_before = [p.detach().clone() for p in model.policy.mlp_extractor.policy_net.parameters()]
    model.learn(3 * PPO_KW["n_steps"])
    assert model.vm_updates == [False, False, False]
    for a, b in zip(before, vm.parameters()):
        assert torch.equal(a, b)
    assert any(not torch.equal(a, b) for a, b in zip(policy_before, model.policy.mlp_extractor.policy_net.parameters()))


class _RuleProbe(BaseCallback):
    """Records, at each rollout end, the update condition and V^M's parameters."""

    def _on_training_start(self):
        self.conditions, self.snapshots = [], []

    def _on_step(self):
        return True

    def _on_rollout_end(self):
        b = self.model.rollout_buffer
        self.conditions.append(bool(b.mc_returns.sum() >= b.values.sum()))
        self.snapshots.append([p.detach().clone() for p in self.model.value_model.parameters()])


@pytest.mark.parametrize("bias", [-5000.0, 5000.0, None])
def test_update_rule_fires_exactly_when_returns_reach_vm(bias):
    vm = MLPValue(14)
    if bias is not None:
        with torch.no_grad():
            vm.net[-1].bias.fill_(bias)
    model = MBBPPO("MlpPolicy", gym.make("MBB/Quadrotor-v0"), variant="vi-update", value_model=vm, **PPO_KW)
    probe = _RuleProbe()
    model.learn(4 * PPO_KW["n_steps"], callback=probe)
    assert model.vm_updates == probe.conditions
    after = probe.snapshots[1:] + [[p.detach().clone() for p in vm.parameters()]]
    for fired, before_iter, after_iter in zip(probe.conditions, probe.snapshots, after):
        changed = any(not torch.equal(a, b) for a, b in zip(before_iter, after_iter))
        assert changed == fired
    if bias is not None:   # far below / above any return: the rule must always / never fire
        assert all(probe.conditions) == (bias < 0) and any(probe.conditions) == (bias < 0)


def test_per_tensor_clipping_bounds_every_tensor():
    w1, w2 = torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(2))
    opt = PerTensorClippedAdam([w1, w2], max_grad_norm=0.5, lr=1.0)
    w1.grad, w2.grad = torch.tensor([300.0, 400.0, 0.0]), torch.tensor([0.1, 0.0])
    opt.step()
    assert torch.linalg.norm(w1.grad) == pytest.approx(0.5) and torch.allclose(w2.grad, torch.tensor([0.1, 0.0]))


def test_td3_critic_target_is_reward_plus_discounted_vm():
    vm = MLPValue(14)
    with torch.no_grad():
        vm.net[-1].bias.fill_(123.0)
    model = MBBTD3("MlpPolicy", gym.make("MBB/Quadrotor-v0"), variant="vi-fixed", value_model=vm,
                   learning_starts=50, gamma=0.99, seed=0, device="cpu")
    model.learn(300)
    batch = model.replay_buffer.sample(64)
    assert batch.dones.sum() > 0   # terminal transitions are in the batch
    captured = {}
    real_loss = torch.nn.functional.mse_loss

    def spy(current, target):
        captured["target"] = target.detach().clone()
        return real_loss(current, target)

    model.replay_buffer.sample = lambda *a, **k: batch
    torch.nn.functional.mse_loss, saved = spy, torch.nn.functional.mse_loss
    try:
        model.train(gradient_steps=1, batch_size=64)
    finally:
        torch.nn.functional.mse_loss = saved
    with torch.no_grad():
        expected = batch.rewards + 0.99 * (1 - batch.dones) * vm(batch.next_observations)
    torch.testing.assert_close(captured["target"], expected)
    for p, q in zip(vm.parameters(), model.policy.value_model.parameters()):
        assert torch.equal(p, q)


def test_variant_arguments_are_checked():
    with pytest.raises(ValueError, match="needs a value_model"):
        MBBPPO("MlpPolicy", gym.make("MBB/Car-v0"), variant="vi-fixed", **PPO_KW)
    with pytest.raises(ValueError, match="unknown variant"):
        MBBPPO("MlpPolicy", gym.make("MBB/Car-v0"), variant="vi-sometimes", **PPO_KW)
    with pytest.raises(ValueError, match="takes no value_model"):
        MBBTD3("MlpPolicy", gym.make("MBB/Car-v0"), variant="baseline", value_model=MLPValue(11))


def _policy_params(model):
    return [p.detach().clone() for n, p in model.policy.named_parameters() if not n.startswith("ghost.")]


def test_ghost_critic_changes_no_policy_step_and_learns_its_returns(tmp_path):
    runs = {}
    for ghost in (False, True):
        torch.manual_seed(0)
        vm = MLPValue(14)
        model = MBBPPO("MlpPolicy", gym.make("MBB/Quadrotor-v0"), variant="vi-fixed", value_model=vm,
                       policy_kwargs=dict(ghost_critic=ghost), **PPO_KW)
        model.learn(3 * PPO_KW["n_steps"])
        runs[ghost] = model
    for a, b in zip(_policy_params(runs[False]), _policy_params(runs[True])):
        assert torch.equal(a, b)   # the ghost has its own random streams and optimiser
    model = runs[True]
    buf = model.rollout_buffer
    # the ghost advantages are GAE(lambda) of the ghost's values on the same batch
    assert buf.ghost_raw_advantages.shape == buf.raw_advantages.shape
    assert not np.allclose(buf.ghost_raw_advantages, buf.raw_advantages)
    # fitting moves the ghost towards its TD(lambda) targets on this batch
    obs = torch.as_tensor(buf.observations.reshape(-1, 14))
    targets = (buf.ghost_raw_advantages + buf.ghost_values).reshape(-1)
    with torch.no_grad():
        before = float(((model.policy.ghost_values(obs).numpy().ravel() - targets) ** 2).mean())
    model._train_ghost()
    with torch.no_grad():
        after = float(((model.policy.ghost_values(obs).numpy().ravel()
                        - (buf.ghost_raw_advantages + buf.ghost_values).reshape(-1)) ** 2).mean())
    assert after < before
    # saved and loaded with the model; V^pi of an MBB run is its ghost
    model.save(tmp_path / "m.zip")
    loaded = MBBPPO.load(tmp_path / "m.zip", device="cpu")
    with torch.no_grad():
        torch.testing.assert_close(loaded.v_pi(obs[:5]), model.policy.ghost_values(obs[:5]))
    assert runs[False].v_pi(obs[:5]) is None


def test_gae_matches_sb3_buffer_for_any_values():
    from mbb_suite.rl.ppo import gae

    rng = np.random.default_rng(0)
    T = 50
    buffer = RolloutBuffer(T, gym.spaces.Box(-1, 1, (3,)), gym.spaces.Box(-1, 1, (2,)), gamma=0.99, gae_lambda=0.9)
    starts = (rng.random(T) < 0.1).astype(np.float32)
    for t in range(T):
        buffer.add(rng.normal(size=(1, 3)), rng.normal(size=(1, 2)), rng.normal(size=1), starts[t:t + 1],
                   torch.as_tensor(rng.normal(size=(1,))), torch.zeros(1))
    last, done = torch.as_tensor(rng.normal(size=(1,))), np.array([False])
    buffer.compute_returns_and_advantage(last, done)
    ours = gae(buffer.rewards, buffer.values, buffer.episode_starts, last.numpy(), done.astype(np.float32), 0.99, 0.9)
    np.testing.assert_allclose(ours, buffer.advantages, rtol=1e-5, atol=1e-5)
