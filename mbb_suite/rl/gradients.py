"""Per-sample policy gradients of PPO's surrogate, with ``torch.func`` (docs/methods.md).

With the sampling policy equal to the current one (ratio 1, no clipping active) the gradient of PPO's
clipped surrogate ``-mean(min(r A, clip(r) A))`` is ``-mean(A grad log pi(a|s))``. The per-sample
gradient of sample i is therefore ``g_i = -A_i grad_theta log pi(a_i|s_i)`` over the policy's own
parameters (actor network, action head, log std; not the value function). :func:`per_sample_gradients`
computes all ``g_i`` in one ``vmap(grad(.))`` call per chunk, no Python loop over samples.

:class:`GradientProbe` runs at every PPO iteration of an MBB run with a ghost V^pi (``mbb-suite train``
with ``gradient_probe``): it stores both raw advantage sets of the batch (V^M and ghost V^pi) and the
largest singular value of the covariance of K per-sample gradients under each, for figure 6.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import torch
from torch.func import functional_call, grad, vmap

from mbb_suite.io.atomic import atomic_path

POLICY_PREFIXES = ("mlp_extractor.policy_net.", "action_net.", "log_std")


def policy_parameters(policy) -> dict[str, torch.Tensor]:
    """The parameters the policy gradient acts on (detached copies), by name."""
    params = {name: p.detach() for name, p in policy.named_parameters() if name.startswith(POLICY_PREFIXES)}
    if "log_std" not in params:
        raise ValueError("per-sample gradients need SB3's diagonal Gaussian policy (a 'log_std' parameter)")
    return params


def flat_dim(params: dict[str, torch.Tensor]) -> int:
    return sum(p.numel() for p in params.values())


def _log_prob(policy, params: dict[str, torch.Tensor], obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """log pi(action | obs) of one sample under ``params`` (SB3's DiagGaussian, no squashing)."""
    features = policy.extract_features(obs[None], policy.pi_features_extractor)   # fixed scaling, no parameters
    net = {k.removeprefix("mlp_extractor.policy_net."): v for k, v in params.items()
           if k.startswith("mlp_extractor.policy_net.")}
    head = {k.removeprefix("action_net."): v for k, v in params.items() if k.startswith("action_net.")}
    mean = functional_call(policy.action_net, head, (functional_call(policy.mlp_extractor.policy_net, net, (features,)),))[0]
    log_std = params["log_std"]
    return torch.sum(-0.5 * ((action - mean) / torch.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi))


def per_sample_gradients(policy, obs: np.ndarray, actions: np.ndarray, advantages: np.ndarray,
                         chunk: int = 4096) -> np.ndarray:
    """``(N, P)`` per-sample gradients ``-A_i grad log pi(a_i|s_i)`` (flattened in parameter order)."""
    params = policy_parameters(policy)
    obs_t = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
    act_t = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
    adv_t = torch.as_tensor(np.asarray(advantages), dtype=torch.float32).reshape(-1)
    if not (len(obs_t) == len(act_t) == len(adv_t)):
        raise ValueError(f"obs, actions and advantages must have one row per sample, got "
                         f"{len(obs_t)}, {len(act_t)}, {len(adv_t)}")

    def loss(p, o, a, adv):
        return -adv * _log_prob(policy, p, o, a)

    per_sample = vmap(grad(loss), in_dims=(None, 0, 0, 0))
    out = []
    with torch.no_grad():
        for start in range(0, len(obs_t), chunk):
            sl = slice(start, start + chunk)
            grads = per_sample(params, obs_t[sl], act_t[sl], adv_t[sl])
            out.append(torch.cat([grads[name].reshape(len(obs_t[sl]), -1) for name in params], dim=1).numpy())
    return np.concatenate(out) if out else np.zeros((0, flat_dim(params)), dtype=np.float32)


def minibatch_gradients(policy, obs, actions, advantages, minibatch: int = 64, chunk: int = 4096) -> np.ndarray:
    """``(N // minibatch, P)`` mean gradients of consecutive minibatches (a trailing partial one dropped),
    reduced chunk by chunk so that N x P per-sample gradients are never held at once."""
    chunk = max(minibatch, chunk - chunk % minibatch)
    n = len(obs) - len(obs) % minibatch
    out = []
    for start in range(0, n, chunk):
        sl = slice(start, min(start + chunk, n))
        g = per_sample_gradients(policy, obs[sl], actions[sl], advantages[sl], chunk=chunk)
        out.append(g.reshape(-1, minibatch, g.shape[1]).mean(axis=1))
    return np.concatenate(out)


def standardise(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return (x - x.mean()) / (x.std() + 1e-8)


def covariance_spectral_norm(gradients: np.ndarray) -> float:
    """Largest singular value of the unbiased sample covariance of the rows of ``gradients`` (K x P).

    Computed from the K x K Gram matrix of the centred rows (same non-zero spectrum, K << P)."""
    g = np.asarray(gradients, dtype=np.float64)
    centred = g - g.mean(axis=0)
    gram = centred @ centred.T / (len(g) - 1)
    return float(np.linalg.eigvalsh(gram)[-1])


class GradientProbe:
    """Per-iteration advantage sets and gradient-covariance norms of an MBB run (figure 6).

    Writes ``DIR/iterNNN.npz`` (raw advantages under V^M and the ghost V^pi) and one row per iteration
    of ``DIR/gradients.csv``: ``iteration, sigma_mbb, sigma_baseline`` (largest singular value of the
    covariance of the first K per-sample gradients, each advantage set standardised over the batch).
    A resumed run rewrites the rows of the iterations it repeats.
    """

    FIELDS = ["iteration", "sigma_mbb", "sigma_baseline"]

    def __init__(self, directory: "str | Path", samples: int = 1024):
        self.dir, self.samples = Path(directory), samples

    def __call__(self, model) -> None:
        buffer = model.rollout_buffer
        if buffer.ghost_raw_advantages is None:
            raise ValueError("GradientProbe needs a ghost V^pi (an MBB variant with ghost_critic=True)")
        iteration = model.num_timesteps // model.n_steps - 1
        mbb, ghost = buffer.raw_advantages.reshape(-1), buffer.ghost_raw_advantages.reshape(-1)
        obs = buffer.observations.reshape(len(mbb), -1)[: self.samples]
        actions = buffer.actions.reshape(len(mbb), -1)[: self.samples]
        sigma = {}
        for name, adv in (("mbb", mbb), ("baseline", ghost)):
            g = per_sample_gradients(model.policy, obs, actions, standardise(adv)[: self.samples])
            sigma[name] = covariance_spectral_norm(g)
        self.dir.mkdir(parents=True, exist_ok=True)
        with atomic_path(self.dir / f"iter{iteration:03d}.npz") as tmp, tmp.open("wb") as fh:
            np.savez(fh, mbb=mbb.astype(np.float32), baseline=ghost.astype(np.float32))
        path = self.dir / "gradients.csv"
        rows = read_probe_rows(path)
        rows[iteration] = {"iteration": iteration, "sigma_mbb": sigma["mbb"], "sigma_baseline": sigma["baseline"]}
        with atomic_path(path) as tmp, tmp.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, self.FIELDS)
            writer.writeheader()
            writer.writerows(rows[k] for k in sorted(rows))


def read_probe_rows(path: "str | Path") -> dict[int, dict]:
    path = Path(path)
    if not path.exists():
        return {}
    with path.open() as fh:
        return {int(r["iteration"]): {"iteration": int(r["iteration"]), "sigma_mbb": float(r["sigma_mbb"]),
                                      "sigma_baseline": float(r["sigma_baseline"])} for r in csv.DictReader(fh)}
