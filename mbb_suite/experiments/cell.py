"""One training cell's configuration and model: :class:`RunConfig` (every argument checked when it is
made), where its results go, its hyper-parameters (``baselines/<algo>.yml`` plus the protocol's
options), its V^M artifact, its env, and :func:`build_model` (the SB3 model of a cell). The checks that
keep a results folder to one budget, task and V^M (:func:`check_cell`, :func:`check_resume`) live here
too. :mod:`mbb_suite.experiments.runner` trains a cell.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import yaml
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.noise import NormalActionNoise

from mbb_suite import envs, task as task_lib, value
from mbb_suite.io.checks import UserError, check_choice, check_int, check_number
from mbb_suite.paths import data_dir
from mbb_suite.rl import MBBPPO, MBBTD3, PerTensorClippedAdam, TaskScaledFeatures, initial_log_std
from mbb_suite.rl import protocol as protocol_lib
from mbb_suite.rl.common import RunningNormFeatures, StandardisedFeatures, TimeoutAsTruncation


@dataclass
class RunConfig:
    task: str
    task_set: tuple[str, ...] = ()       # key=value overrides of the task file (a task variant)
    algo: str = "ppo"
    variant: str = "baseline"
    lam: float = 1.0
    seed: int = 0
    timesteps: int | None = None         # default: the YAML's n_timesteps
    out: str = "results"
    vm: str | None = None                # V^M artifact; default baselines/vm_<source>_<task>.pt
    eval_every: int = 10240
    eval_episodes: int = 5
    checkpoint_every: int = 10240
    snapshot_iterations: tuple[int, ...] = ()   # PPO: also save the policy after these iterations
    replay_every: int = 0                # Rerun: record evaluation episodes every N iterations (0: never)
    replay_episodes: int = 2
    recorder: str = "rerun"              # the training recorder plugin (runner.recorder) that replays use
    gradient_probe: bool = False         # PPO: per-iteration advantage ranges and gradient covariance (fig6)
    ghost_critic: bool | None = None     # PPO MBB variants: also fit a ghost V^pi; None: where it is read
                                         # (replays, snapshots for fig5, the gradient probe of fig6)
    protocol: str = "fair"               # training machinery (mbb_suite.rl.protocol): "fair" or "paper"
    protocol_options: dict = field(default_factory=dict)   # single options flipped on top of the protocol
    overrides: dict = field(default_factory=dict)   # extra hyper-parameters (tests, quick runs)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Refuse out-of-range settings up front (:class:`UserError` naming the ``mbb-suite train`` flag,
        or the field where there is none)."""
        from mbb_suite.rl.ppo import VARIANTS
        from mbb_suite.rl.td3 import VARIANTS as TD3_VARIANTS

        check_choice("--algo", self.algo, ("ppo", "td3"))
        check_choice("--variant", self.variant, VARIANTS if self.algo == "ppo" else TD3_VARIANTS)
        check_number("--lam", self.lam, 0.0, 1.0)
        check_int("--seed", self.seed, 0, 2**32 - 1)
        check_int("--timesteps", self.timesteps, 1, optional=True)
        check_int("--eval-every", self.eval_every, 1)
        check_int("--eval-episodes", self.eval_episodes, 1)
        check_int("checkpoint_every", self.checkpoint_every, 1)
        check_int("replay_every", self.replay_every, 0)
        check_int("replay_episodes", self.replay_episodes, 1)
        for k in self.snapshot_iterations:
            check_int("snapshot_iterations", k, 0)
        protocol_lib.check(self.protocol, self.protocol_options)
        if not isinstance(self.overrides, dict):
            raise UserError(f"overrides must be a dict of hyper-parameters, got {self.overrides!r}")

    @property
    def wants_ghost(self) -> bool:
        """Whether an MBB PPO arm fits the ghost V^pi: ``ghost_critic``, or (None) when something reads it --
        Rerun replays (V^pi along the path), policy snapshots (fig5's baseline advantages), the gradient
        probe. The ghost never changes the policy's steps; it costs ~25 % of an MBB cell's time."""
        if self.ghost_critic is not None:
            return bool(self.ghost_critic) or self.gradient_probe
        return bool(self.replay_every or self.snapshot_iterations or self.gradient_probe)

    @property
    def cell(self) -> str:
        lam = f"lam{self.lam:g}" if self.algo == "ppo" else "lam-"
        return f"{self.algo}-{self.variant}-{lam}{protocol_lib.suffix(self.protocol, self.protocol_options, self.algo, self.variant)}"

    @property
    def label(self) -> str:
        """``<out>/<task>/<cell>/seed<k>`` without loading the task (for reports)."""
        variant = f"[{' '.join(self.task_set)}]" if self.task_set else ""
        return f"{self.out}/{Path(self.task).stem}{variant}/{self.cell}/seed{self.seed}"

    def load_task(self) -> task_lib.Task:
        return task_lib.load(self.task, self.task_set)

    def run_dir(self) -> Path:
        return Path(self.out) / task_folder(self.load_task()) / self.cell / f"seed{self.seed}"


def task_folder(task: task_lib.Task) -> str:
    """A task's results folder: its name, plus the hash of the resolved task for a ``--set`` variant."""
    return f"{task.name}-set-{task.hash[:8]}" if task.overrides else task.name


def hyperparameters(algo: str, env_id: str) -> dict:
    """The rl-zoo-style hyper-parameters of ``baselines/<algo>.yml`` for ``env_id``."""
    path = data_dir("baselines") / f"{algo}.yml"
    table = yaml.safe_load(path.read_text())
    if env_id not in table:
        raise ValueError(f"{path}: no entry for {env_id!r} (have {sorted(table)})")
    return dict(table[env_id])


def cell_hyperparameters(cfg: RunConfig, task: "task_lib.Task | None" = None) -> dict:
    """A cell's hyper-parameters as ``config.json`` records them: ``baselines/<algo>.yml`` for its task's
    env id with the cell's ``overrides`` on top (the protocol's ``vf_coef`` / ``td3_lr`` are applied by
    :func:`build_model` and recorded under ``protocol``)."""
    task = task or cfg.load_task()
    return {**hyperparameters(cfg.algo, _env_id(task)), **cfg.overrides}


def cell_budget(cfg: RunConfig, hyper: "dict | None" = None) -> int:
    """A cell's total steps: ``timesteps``, else ``n_timesteps`` of its :func:`cell_hyperparameters`
    (``hyper``, when the caller has them already)."""
    return int(cfg.timesteps or (hyper or cell_hyperparameters(cfg))["n_timesteps"])


def _policy_kwargs(text: str) -> dict:
    return eval(text, {"__builtins__": {}}, {"dict": dict, "nn": torch.nn})  # rl-zoo's string convention


def default_vm_path(task: task_lib.Task, variant: str, gamma: float = 0.998) -> Path:
    """The V^M artifact of an MBB ``variant`` (``vi-*`` / ``mpc-*``) for ``task`` and ``gamma``:
    :func:`mbb_suite.value.default_artifact`."""
    return value.default_artifact(task, variant.split("-")[0], gamma)


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _env_id(task: task_lib.Task) -> str:
    """The registered id of the task (its hyper-parameters in ``baselines/<algo>.yml``); a custom task
    takes its robot's v1 id."""
    ids = {"car": envs.ENV_IDS["car"], "quadrotor": envs.ENV_IDS["quadrotor"]}
    return envs.ENV_IDS.get(task.name, ids[task.robot.name])


def _make_env(task: task_lib.Task, seed: int, timeout: str = "terminal") -> gym.Env:
    """The training env, monitored; ``timeout="truncation"`` ends the step limit as a truncation (TD3 then
    bootstraps it; the protocol option ``td3_timeout``)."""
    env = envs.make(task)
    if timeout == "truncation":
        env = TimeoutAsTruncation(env)
    env = Monitor(env, info_keywords=("event",))
    env.reset(seed=seed)
    env.action_space.seed(seed)
    return env


def check_cell(cfg: RunConfig) -> None:
    """A results folder holds one budget: reusing it with another one would mix runs silently."""
    run_dir, overrides = cfg.run_dir(), cfg.overrides
    path = run_dir / "config.json"
    if not path.exists():
        return
    total = cell_budget(cfg)
    old = json.loads(path.read_text())
    if old.get("total_timesteps") != total or old.get("run", {}).get("overrides", {}) != json.loads(
            json.dumps(overrides, default=str)):
        raise UserError(f"{run_dir} holds a run with {old.get('total_timesteps')} steps and overrides "
                        f"{old.get('run', {}).get('overrides')}, but {total} steps and {overrides} were asked for: "
                        f"use another --out (or delete that folder)")


def _changed_since(run_dir: Path, task: task_lib.Task) -> str:
    """A note for a finished cell whose task has changed since (it is kept, not retrained)."""
    try:
        old = json.loads((run_dir / "config.json").read_text()).get("task_hash")
    except (OSError, ValueError):
        return ""
    if old and old != task.hash:
        return f" (note: trained with task_hash {old}, the task is now {task.hash}; delete {run_dir} to retrain it)"
    return ""


def check_resume(run_dir: Path, task: task_lib.Task, vm_path: "str | None") -> None:
    """Resuming needs the task and V^M the cell started with: otherwise its progress.csv would mix
    two reward definitions (or two baselines). Compares ``config.json``'s ``task_hash`` and
    ``vm.sha256`` with the current ones."""
    path = run_dir / "config.json"
    if not path.exists():
        return
    old = json.loads(path.read_text())
    if old.get("task_hash") and old["task_hash"] != task.hash:
        raise UserError(f"{run_dir}: cannot resume, the task changed since this cell started: task_hash "
                        f"{old['task_hash']} in config.json, {task.hash} now ({task.path}); restore the task, "
                        f"use another --out, or delete {run_dir} to restart the cell")
    old_vm = (old.get("vm") or {}).get("sha256")
    if old_vm and vm_path:
        new_vm = _sha256(Path(vm_path))
        if new_vm != old_vm:
            raise UserError(f"{run_dir}: cannot resume, the V^M artifact changed since this cell started: vm.sha256 "
                            f"{old_vm} in config.json ({old['vm'].get('path')}), {new_vm} now ({vm_path}); restore "
                            f"it, use another --out, or delete {run_dir} to restart the cell")


def _identity_digest(task_hash: str, vm_sha256: "str | None", total: int, hyper: dict, resolved: dict,
                     algo: str, variant: str) -> str:
    fields = {"task_hash": task_hash, "vm_sha256": vm_sha256 or "", "total_timesteps": int(total),
              "hyperparameters": hyper,   # the options as the cell's folder name counts them: shared cells alike
              "protocol": protocol_lib.identity_options(resolved, algo, variant)}
    text = json.dumps(json.loads(json.dumps(fields, default=str)), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def cell_identity(cfg: RunConfig) -> str:
    """A digest of everything a cell's training depends on beyond its folder's name: the resolved task
    (its hash), the V^M artifact's bytes, the budget, the hyper-parameters with the cell's overrides and
    the resolved protocol options that can change this arm (those its folder name counts). Two cells with the same folder name and identity train alike; the
    ablation study's per-seed ledger keys its archived results by both."""
    task = cfg.load_task()
    hyper = cell_hyperparameters(cfg, task)
    total = cell_budget(cfg, hyper)
    vm_path = cell_vm_path(cfg, task, hyper["gamma"])
    return _identity_digest(task.hash, _sha256(Path(vm_path)) if vm_path else None, total, hyper,
                            protocol_options(cfg, task), cfg.algo, cfg.variant)


def recorded_identity(run_dir: "str | Path") -> "str | None":
    """:func:`cell_identity` of the run in ``run_dir``, from its ``config.json`` (None without one)."""
    try:
        config = json.loads((Path(run_dir) / "config.json").read_text())
    except (OSError, ValueError):
        return None
    return _identity_digest(config.get("task_hash", ""), (config.get("vm") or {}).get("sha256"),
                            config.get("total_timesteps", 0), config.get("hyperparameters", {}),
                            (config.get("protocol") or {}).get("resolved", {}),
                            config.get("run", {}).get("algo", "ppo"), config.get("run", {}).get("variant", "baseline"))


def protocol_options(cfg: RunConfig, task: task_lib.Task) -> dict:
    """The cell's resolved protocol options (:func:`mbb_suite.rl.protocol.resolve`)."""
    return protocol_lib.resolve(cfg.protocol, cfg.protocol_options, task)


def cell_vm_path(cfg: RunConfig, task: task_lib.Task, gamma: float) -> "str | None":
    """The V^M artifact of a cell: ``--vm``, else the reference V^M when the protocol asks for it and one
    was recovered for the task and source (:func:`mbb_suite.rl.protocol.reference_vm`: the car's VI
    network), else the suite's (:func:`default_vm_path`; config.json records which); None for a baseline."""
    if cfg.variant == "baseline":
        return None
    if cfg.vm:
        return cfg.vm
    source = protocol_options(cfg, task)["vm_source"]
    if source.startswith("reference"):
        path = protocol_lib.reference_vm(task, cfg.variant, cfg.algo, source)
        if path is not None:
            return str(data_dir("baselines") / path)
    return str(default_vm_path(task, cfg.variant, gamma))


def _load_vm(cfg: RunConfig, task: task_lib.Task, path: str, gamma: float):
    """Load a cell's V^M; an artifact discounted per backup instead of by gamma (D6 overridden, the
    reference's) only where the cell asked for it (the protocol's reference V^M, or ``--vm``)."""
    allowed = bool(cfg.vm) or protocol_options(cfg, task)["vm_source"].startswith("reference")
    if value.read_metadata(path).get("discount_override") and allowed:
        # its discount is per backup, not the RL gamma: used as it is at any gamma, as the reference did
        return value.load(path, task=task, discount_override=True)
    return value.load(path, task=task, gamma=gamma)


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


def build_model(cfg: RunConfig, task: task_lib.Task, env: gym.Env):
    """The SB3 model of a cell, from ``baselines/<algo>.yml`` plus the MBB settings and the protocol's
    options (applied before the cell's ``overrides``)."""
    options = protocol_options(cfg, task)
    hyper = hyperparameters(cfg.algo, _env_id(task))
    if cfg.algo == "ppo":
        hyper["vf_coef"] = options["vf_coef"]
    else:
        hyper["learning_rate"] = options["td3_lr"]
    hyper.update(cfg.overrides)
    hyper.pop("n_envs", None)
    hyper.pop("n_timesteps", None)
    policy = hyper.pop("policy")
    policy_kwargs = _policy_kwargs(hyper.pop("policy_kwargs", "dict()"))
    vm = None
    vm_path = cell_vm_path(cfg, task, hyper["gamma"])
    if vm_path is not None:
        vm = _load_vm(cfg, task, vm_path, hyper["gamma"])
        if options["vm_clip"] == "returns":
            vm = value.ClippedValue(vm, *value.return_range(task))
    extractor, extractor_kwargs = _features(options, task, vm, cfg.algo)
    policy_kwargs.update(features_extractor_class=extractor, features_extractor_kwargs=extractor_kwargs)
    common = dict(seed=cfg.seed, device="cpu", verbose=0)
    if cfg.algo == "ppo":
        if vm is not None:   # no V^pi head; a ghost V^pi for replays and the gradient figures
            policy_kwargs["net_arch"] = dict(pi=policy_kwargs["net_arch"]["pi"], vf=[])
            policy_kwargs["ghost_critic"] = cfg.wants_ghost
        policy_kwargs.update(optimizer_class=PerTensorClippedAdam,
                             optimizer_kwargs={"eps": 1e-5, "max_grad_norm": hyper.pop("max_grad_norm")})
        policy_kwargs.pop("log_std_init", None)
        model = MBBPPO(policy, env, variant=cfg.variant, value_model=vm, gae_lambda=cfg.lam,
                       max_grad_norm=math.inf, policy_kwargs=policy_kwargs, kl_stop=options["kl_stop"],
                       policy_loss=options["policy_loss"], forced_reset=options["forced_reset"],
                       **{k: v for k, v in hyper.items() if k != "gae_lambda"}, **common)
        # The initial policy's spread is the task's [action] init_std in physical units (D8), per action.
        with torch.no_grad():
            model.policy.log_std.copy_(torch.as_tensor(initial_log_std(task), dtype=torch.float32))
        return model
    if cfg.algo == "td3":
        noise_type, noise_std = hyper.pop("noise_type", None), hyper.pop("noise_std", 0.1)
        if noise_type == "normal":
            hyper["action_noise"] = NormalActionNoise(np.zeros(2), noise_std * np.ones(2))
        return MBBTD3(policy, env, variant=cfg.variant, value_model=vm, policy_kwargs=policy_kwargs, **hyper, **common)
    raise ValueError(f"unknown algo {cfg.algo!r}, expected 'ppo' or 'td3'")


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
