"""Per-sample policy gradients (torch.func) against autograd, and the covariance norm of fig6."""

import numpy as np
import pytest
import torch

import mbb_suite  # noqa: F401
from mbb_suite import task as task_lib
from mbb_suite.experiments.runner import RunConfig, build_model, make_env, resolve
from mbb_suite.rl.gradients import (covariance_spectral_norm, minibatch_gradients, per_sample_gradients,
                                    policy_parameters)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def batch():
    spec = resolve(RunConfig(task="trap_goal", overrides={"n_steps": 128, "n_epochs": 1}))
    model = build_model(spec, make_env(spec))
    model.learn(256)   # a trained (non-initial) policy
    buf = model.rollout_buffer
    return model, buf.observations.reshape(128, -1), buf.actions.reshape(128, -1), buf.advantages.reshape(-1)


def test_per_sample_gradient_equals_autograd_on_single_samples(batch):
    model, obs, actions, adv = batch
    grads = per_sample_gradients(model.policy, obs, actions, adv)
    names = list(policy_parameters(model.policy))
    assert grads.shape == (128, sum(p.numel() for n, p in model.policy.named_parameters() if n in names))
    for i in (0, 17, 127):
        model.policy.zero_grad()
        _, log_prob, _ = model.policy.evaluate_actions(torch.as_tensor(obs[i:i + 1]), torch.as_tensor(actions[i:i + 1]))
        (-float(adv[i]) * log_prob.sum()).backward()
        reference = torch.cat([dict(model.policy.named_parameters())[n].grad.reshape(-1) for n in names]).numpy()
        np.testing.assert_allclose(grads[i], reference, rtol=1e-4, atol=1e-5)
    # the value head gets no gradient: only the actor's parameters are differentiated
    assert not any(n.startswith(("value_net", "mlp_extractor.value_net")) for n in names)


def test_minibatch_gradient_is_the_mean_of_its_samples_and_the_ppo_surrogate_gradient(batch):
    model, obs, actions, adv = batch
    per = per_sample_gradients(model.policy, obs, actions, adv, chunk=50)   # chunking does not change results
    mb = minibatch_gradients(model.policy, obs, actions, adv, minibatch=64, chunk=64)
    np.testing.assert_allclose(mb, per.reshape(2, 64, -1).mean(axis=1), rtol=1e-4, atol=1e-6)
    # PPO's clipped surrogate at ratio 1 has the same gradient
    model.policy.zero_grad()
    o, a = torch.as_tensor(obs[:64]), torch.as_tensor(actions[:64])
    _, log_prob, _ = model.policy.evaluate_actions(o, a)
    ratio = torch.exp(log_prob - log_prob.detach())
    A = torch.as_tensor(adv[:64])
    (-torch.min(ratio * A, torch.clamp(ratio, 0.8, 1.2) * A).mean()).backward()
    names = list(policy_parameters(model.policy))
    ref = torch.cat([dict(model.policy.named_parameters())[n].grad.reshape(-1) for n in names]).numpy()
    np.testing.assert_allclose(mb[0], ref, rtol=1e-3, atol=1e-5)


def test_covariance_spectral_norm_matches_the_dense_covariance():
    rng = np.random.default_rng(0)
    g = rng.normal(size=(40, 7)) * np.arange(1, 8)
    assert covariance_spectral_norm(g) == pytest.approx(np.linalg.norm(np.cov(g.T), 2))
    g = rng.normal(size=(10, 300))   # K < P: Gram-matrix route
    assert covariance_spectral_norm(g) == pytest.approx(np.linalg.norm(np.cov(g.T), 2))


def test_shape_mismatch_is_an_error(batch):
    model, obs, actions, adv = batch
    with pytest.raises(ValueError, match="one row per sample"):
        per_sample_gradients(model.policy, obs, actions[:5], adv)
