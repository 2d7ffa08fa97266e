"""A resolved cell's model and env: :func:`build_model` (the SB3 model of a :class:`CellSpec`),
:func:`make_env`, and the checks that keep a results folder to one budget, task and V^M
(:func:`check_cell`, :func:`check_resume`). The cell is resolved once, by
:func:`mbb_suite.experiments.spec.resolve` (re-exported here with :class:`RunConfig`);
:mod:`mbb_suite.experiments.runner` trains it.
"""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import NormalActionNoise

from mbb_suite import envs, task as task_lib, value
from mbb_suite.io.checks import UserError
from mbb_suite.rl import MBBPPO, MBBTD3, PerTensorClippedAdam, TaskScaledFeatures, initial_log_std
from mbb_suite.rl.common import RunningNormFeatures, StandardisedFeatures, TimeoutAsTruncation
from mbb_suite.experiments.spec import CellSpec, RunConfig, recorded_identity, resolve  # noqa: F401  (re-exported)


def _policy_kwargs(text: str) -> dict:
    return eval(text, {"__builtins__": {}}, {"dict": dict, "nn": torch.nn})  # rl-zoo's string convention


def make_env(spec: CellSpec) -> gym.Env:
    """The training env of a cell, monitored and seeded; under ``td3_timeout = "truncation"`` (TD3) the
    step limit ends as a truncation (TD3 then bootstraps it). An arena family's cell: the family's env on
    the first ``n_arenas`` arenas of its train split (``MBB/CarArena-v1``)."""
    if spec.family is not None:
        from mbb_suite.vi.arenas import arena_env

        env = arena_env(spec.family, "train", spec.n_arenas)
    else:
        env = envs.make(spec.task)
    if spec.algo == "td3" and spec.options["td3_timeout"] == "truncation":
        env = TimeoutAsTruncation(env)
    env = Monitor(env, info_keywords=("event",))
    env.reset(seed=spec.seed)
    env.action_space.seed(spec.seed)
    return env


def check_cell(spec: CellSpec) -> None:
    """A results folder holds one budget: reusing it with another one would mix runs silently."""
    path = spec.run_dir / "config.json"
    if not path.exists():
        return
    old = json.loads(path.read_text())
    overrides = spec.run.overrides
    if old.get("total_timesteps") != spec.total_timesteps or old.get("run", {}).get("overrides", {}) != json.loads(
            json.dumps(overrides, default=str)):
        raise UserError(f"{spec.run_dir} holds a run with {old.get('total_timesteps')} steps and overrides "
                        f"{old.get('run', {}).get('overrides')}, but {spec.total_timesteps} steps and {overrides} "
                        f"were asked for: use another --out (or delete that folder)")


def changed_since(spec: CellSpec) -> str:
    """A note for a finished cell whose recorded identity is not the spec's (it is kept, not retrained):
    which of the task and the V^M changed."""
    try:
        old = json.loads((spec.run_dir / "config.json").read_text())
    except (OSError, ValueError):
        return ""
    notes = []
    if old.get("task_hash") and old["task_hash"] != spec.task.hash:
        notes.append(f"trained with task_hash {old['task_hash']}, the task is now {spec.task.hash}")
    old_vm = (old.get("vm") or {}).get("sha256")
    if old_vm and spec.vm_sha256 and old_vm != spec.vm_sha256:
        notes.append(f"trained with V^M sha256 {old_vm[:12]}, the V^M is now {spec.vm_sha256[:12]}")
    if not notes and recorded_identity(spec.run_dir) not in (None, spec.identity):
        notes.append(f"trained with identity {recorded_identity(spec.run_dir)}, the cell's is now {spec.identity}")
    return f" (note: {'; '.join(notes)}; delete {spec.run_dir} to retrain it)" if notes else ""


def check_resume(spec: CellSpec) -> None:
    """Resuming needs the task and V^M the cell started with: otherwise its progress.csv would mix
    two reward definitions (or two baselines). Compares ``config.json``'s ``task_hash`` and
    ``vm.sha256`` with the spec's."""
    run_dir, path = spec.run_dir, spec.run_dir / "config.json"
    if not path.exists():
        return
    old = json.loads(path.read_text())
    if old.get("task_hash") and old["task_hash"] != spec.task.hash:
        raise UserError(f"{run_dir}: cannot resume, the task changed since this cell started: task_hash "
                        f"{old['task_hash']} in config.json, {spec.task.hash} now ({spec.task.path}); restore the "
                        f"task, use another --out, or delete {run_dir} to restart the cell")
    old_vm = (old.get("vm") or {}).get("sha256")
    if old_vm and spec.vm_sha256 and spec.vm_sha256 != old_vm:
        raise UserError(f"{run_dir}: cannot resume, the V^M artifact changed since this cell started: vm.sha256 "
                        f"{old_vm} in config.json ({old['vm'].get('path')}), {spec.vm_sha256} now "
                        f"({spec.vm_path}); restore it, use another --out, or delete {run_dir} to restart the cell")


def load_vm(spec: CellSpec):
    """The cell's V^M (None for a baseline): an artifact discounted per backup instead of by gamma (the
    reference's, ``docs/design.md`` D6) only where the cell asked for it (the protocol's reference V^M,
    or ``--vm``); clamped to the task's returns under ``vm_clip = "returns"``. An arena family's cell: the
    per-arena VI grid at the cell's gamma (:class:`mbb_suite.value.arenas.ArenaValue`)."""
    if spec.vm_path is None:
        return None
    path = spec.vm_file or spec.vm_path   # a byte-identical copy where this node cannot read vm_path (Ray)
    if spec.vm_kind == "arena-grid":
        from mbb_suite.value.arenas import ArenaValue

        vm = ArenaValue(spec.family, gamma=spec.gamma)
    elif spec.vm_discount_override:
        # its discount is per backup, not the RL gamma: used as it is at any gamma, as the reference did
        vm = value.load(path, task=spec.task, discount_override=True)
    else:
        vm = value.load(path, task=spec.task, gamma=spec.gamma)
    if spec.options["vm_clip"] == "returns":
        vm = value.ClippedValue(vm, *value.return_range(spec.task))
    return vm


def _features(options: dict, task: task_lib.Task, vm, algo: str = "ppo") -> tuple[type, dict]:
    """The policy input of an arm: the fixed task scaling (``normalisation="task"``), else (``per-arm``) the
    V^M network's own input standardisation for an MBB arm with a network V^M, a running mean/std for
    the baseline and for a grid V^M (the reference's ``vi_gd``)."""
    if options["normalisation"] == "task" or algo == "td3":   # TD3: the task scaling under every protocol
        return TaskScaledFeatures, {"task": task.source}
    network = getattr(vm, "model", vm)   # value.load wraps an MLPValue
    if network is not None and hasattr(network, "obs_mean"):
        return StandardisedFeatures, {"mean": network.obs_mean.tolist(), "std": network.obs_std.tolist()}
    return RunningNormFeatures, {}


def build_model(spec: CellSpec, env: gym.Env):
    """The SB3 model of a cell: :attr:`CellSpec.hyperparameters` (the YAML's with the protocol, its
    options, λ and the cell's overrides applied) plus the MBB settings."""
    hyper = dict(spec.hyperparameters)
    for key in ("n_envs", "n_timesteps"):
        hyper.pop(key, None)
    policy = hyper.pop("policy")
    policy_kwargs = _policy_kwargs(hyper.pop("policy_kwargs", "dict()"))
    vm = load_vm(spec)
    extractor, extractor_kwargs = _features(spec.options, spec.task, vm, spec.algo)
    policy_kwargs.update(features_extractor_class=extractor, features_extractor_kwargs=extractor_kwargs)
    common = dict(seed=spec.seed, device="cpu", verbose=0)
    if spec.algo == "ppo":
        if vm is not None:   # no V^pi head; a ghost V^pi for replays and the gradient figures
            policy_kwargs["net_arch"] = dict(pi=policy_kwargs["net_arch"]["pi"], vf=[])
            policy_kwargs["ghost_critic"] = spec.run.wants_ghost
        policy_kwargs.update(optimizer_class=PerTensorClippedAdam,
                             optimizer_kwargs={"eps": 1e-5, "max_grad_norm": hyper.pop("max_grad_norm")})
        policy_kwargs.pop("log_std_init", None)
        options = spec.options
        model = MBBPPO(policy, env, variant=spec.variant, value_model=vm, max_grad_norm=math.inf,
                       policy_kwargs=policy_kwargs, kl_stop=options["kl_stop"], policy_loss=options["policy_loss"],
                       forced_reset=options["forced_reset"], **hyper, **common)
        # The initial policy's spread is the task's [action] init_std in physical units (D8), per action.
        with torch.no_grad():
            model.policy.log_std.copy_(torch.as_tensor(initial_log_std(spec.task), dtype=torch.float32))
        return model
    if spec.algo == "td3":
        noise_type, noise_std = hyper.pop("noise_type", None), hyper.pop("noise_std", 0.1)
        if noise_type == "normal":
            hyper["action_noise"] = NormalActionNoise(np.zeros(2), noise_std * np.ones(2))
        return MBBTD3(policy, env, variant=spec.variant, value_model=vm, policy_kwargs=policy_kwargs, **hyper, **common)
    raise ValueError(f"unknown algo {spec.algo!r}, expected 'ppo' or 'td3'")


def parse_options(texts) -> dict:
    """``["kl_stop=0.5", "forced_reset=true"]`` -> ``{"kl_stop": 0.5, "forced_reset": True}`` (TOML values;
    a bare word is a string)."""
    import tomllib

    options = {}
    for text in texts:
        key, sep, raw = text.partition("=")
        if not sep or not key.strip():
            raise UserError(f"--option {text!r}: expected KEY=VALUE, e.g. kl_stop=0.5")
        try:
            value = tomllib.loads(f"v = {raw.strip()}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw.strip()
        options[key.strip()] = value
    return options
