"""Training protocols: the reference code's training machinery as options (docs/design.md D9).

The paper's runs differed from a textbook PPO/TD3 comparison in settings the paper does not describe,
some of which treat the arms differently. Each is an option here, recorded (resolved) in every run's
``config.json``; two named protocols combine them:

==================  =========================  ==============================================================
option              ``fair`` (default)         ``paper`` (the reference code)
==================  =========================  ==============================================================
``normalisation``   ``task``: one fixed task   ``per-arm``: the baseline's policy and critic see a running
                    scaling for every arm      mean/std (eps 1e-2, std >= 0.1, updated with each batch before
                                               the update, clipped to +-5); an MBB arm with a network V^M feeds
                                               its policy that network's fixed input standardisation (clipped
                                               to +-5); an MBB arm with a grid V^M the running one
``kl_stop``         ``none``                   ``auto``: inside each epoch, skip the remaining minibatches once
                                               a minibatch's mean KL(old || new) >= 0.5 (car), 0.015
                                               (quadrotor), 0.05 (Trap-Goal)
``forced_reset``    ``false``                  ``true``: the env is reset at every rollout cut (1024 steps; the
                                               cut episode is bootstrapped with V(s_cut)), its step counter
                                               carried over into the new episode; ``"fresh"`` (an ablation,
                                               in no protocol): the same reset with the counter restarted
``vf_coef``         0.5 (SB3)                  1.0
``vm_source``       ``suite``: our V^M (D6)    ``reference``: the car's VI V^M is the network the paper's runs
                                               loaded (``baselines/vm_vi_car_reference.pt``, 0.93 per 0.6 s
                                               backup; TD3: its raw grid); ``reference-grid``: the raw grid
                                               (``vi_car_reference.npz``) for PPO too; arms without a
                                               recovered reference V^M (the car's MPC V^M, the quadrotor
                                               tasks) keep ours
``policy_loss``     ``clip`` (PPO)             ``clip``; ``pg`` is the reference's A2C (no ratio, no clipping:
                                               loss = -mean(A log pi(a|s))), for its Trap-Goal tuning
``td3_lr``          1e-3 (Table II)            3e-4 (the code)
``td3_timeout``     ``terminal`` (D5)          ``truncation``: the step limit bootstraps r + gamma V(s'), the
                                               timeout reward still paid
``vm_clip``         ``none``                   ``none``; ``returns`` (an ablation, in no protocol): V^M clamped
                                               to the range of returns the task allows (its event rewards and
                                               0, :func:`mbb_suite.value.return_range`) wherever it is read
==================  =========================  ==============================================================

``resolve(protocol, options, task)`` returns the full option dict for a task (``auto`` and
``reference`` resolved), raising :class:`~mbb_suite.io.checks.UserError` naming a bad option or value.
"""

from __future__ import annotations

import hashlib
import json
import math

from mbb_suite.io.checks import UserError

FAIR = {"normalisation": "task", "kl_stop": "none", "forced_reset": False, "vf_coef": 0.5, "vm_source": "suite",
        "policy_loss": "clip", "td3_lr": 1e-3, "td3_timeout": "terminal", "vm_clip": "none"}
PAPER = {"normalisation": "per-arm", "kl_stop": "auto", "forced_reset": True, "vf_coef": 1.0,
         "vm_source": "reference", "policy_loss": "clip", "td3_lr": 3e-4, "td3_timeout": "truncation", "vm_clip": "none"}
PROTOCOLS = {"fair": FAIR, "paper": PAPER}
CHOICES = {"normalisation": ("task", "per-arm"), "vm_source": ("suite", "reference", "reference-grid"),
           "policy_loss": ("clip", "pg"), "td3_timeout": ("terminal", "truncation"), "vm_clip": ("none", "returns")}
# Options added after cells were archived, with the value every earlier run had: at that value they are
# left out of a cell's identity (mbb_suite.experiments.cell), so the earlier cells keep theirs.
LATER = {"vm_clip": "none"}
KL_STOP = {"car": 0.5, "quadrotor": 0.015, "trap_goal": 0.05}   # the reference's thresholds per task family
# The recovered reference V^M artifacts (in baselines/), by task family and V^M source. The car's MPC
# network was recovered without its input standardisation, the quadrotor's V^M not at all: those arms
# use the suite's V^M under every protocol.
# PPO loaded the network, TD3 the raw grid (the reference's TD3.py).
REFERENCE_VM = {("car", "vi", "ppo"): "vm_vi_car_reference.pt", ("car", "vi", "td3"): "vi_car_reference.npz"}


def check(protocol: str, options: dict) -> None:
    """Refuse an unknown protocol, option or value (``UserError`` naming it)."""
    if protocol not in PROTOCOLS:
        raise UserError(f"--protocol: unknown protocol {protocol!r}, expected one of {sorted(PROTOCOLS)}")
    if not isinstance(options, dict):
        raise UserError(f"protocol options must be a table of option = value, got {options!r}")
    for key, value in options.items():
        if key not in FAIR:
            raise UserError(f"protocol option {key!r} is unknown, expected one of {sorted(FAIR)}")
        if key in CHOICES:
            if value not in CHOICES[key]:
                raise UserError(f"protocol option {key}: expected one of {list(CHOICES[key])}, got {value!r}")
        elif key == "forced_reset":
            if not isinstance(value, bool) and value != "fresh":
                raise UserError(f"protocol option forced_reset: expected true, false or 'fresh', got {value!r}")
        elif key == "kl_stop":
            if value not in ("none", "auto") and not _positive(value):
                raise UserError(f"protocol option kl_stop: expected 'none', 'auto' or a KL > 0, got {value!r}")
        elif not _positive(value):
            raise UserError(f"protocol option {key}: expected a number > 0, got {value!r}")


def _positive(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0


def family(task) -> str:
    """``car``, ``quadrotor`` or ``trap_goal`` (a quadrotor task with a trap region)."""
    if task.robot.name == "car":
        return "car"
    return "trap_goal" if getattr(task, "trap", None) is not None else "quadrotor"


def resolve(protocol: str, options: dict, task) -> dict:
    """The protocol's options with ``options`` applied, ``auto``/``reference`` resolved for ``task``:
    ``kl_stop`` becomes a number or None, ``vm_source`` ``reference`` only where one was recovered."""
    check(protocol, options)
    resolved = {**PROTOCOLS[protocol], **options}
    kin = family(task)
    if resolved["kl_stop"] == "auto":
        resolved["kl_stop"] = KL_STOP[kin]
    elif resolved["kl_stop"] == "none":
        resolved["kl_stop"] = None
    else:
        resolved["kl_stop"] = float(resolved["kl_stop"])
    if resolved["vm_source"].startswith("reference") and not any(k[0] == kin for k in REFERENCE_VM):
        resolved["vm_source"] = "suite"   # no reference V^M was recovered for this task
    for key in ("vf_coef", "td3_lr"):
        resolved[key] = float(resolved[key])
    return resolved


# The options that can change an arm's training (the others are dropped from its cell's identity, so
# e.g. the baseline of ``vm_source = "reference"`` is the baseline of the protocol itself). TD3 keeps
# the task's fixed input scaling under every protocol (the reference TD3 had no normaliser).
RELEVANT = {"ppo": {"normalisation", "kl_stop", "forced_reset", "vf_coef", "vm_source", "policy_loss", "vm_clip"},
            "td3": {"td3_lr", "td3_timeout", "vm_source", "vm_clip"}}


def effective(protocol: str, options: dict, algo: str = "ppo", variant: str = "baseline") -> dict:
    """The options that change this arm's training: those relevant to ``algo``/``variant`` (``vm_source``
    and ``vm_clip`` only for MBB arms, ``vf_coef`` not for a frozen V^M) whose value differs from the protocol's own."""
    check(protocol, options)
    relevant = relevant_options(algo, variant)
    return {k: v for k, v in options.items() if k in relevant and v != PROTOCOLS[protocol][k]}


def relevant_options(algo: str, variant: str) -> set:
    """The options that can change the training of an ``algo``/``variant`` arm (``vm_source`` and
    ``vm_clip`` only for MBB arms, ``vf_coef`` not for a frozen V^M)."""
    relevant = set(RELEVANT[algo])
    if variant == "baseline":
        relevant -= {"vm_source", "vm_clip"}
    if variant.endswith("-fixed"):
        relevant.discard("vf_coef")   # the value loss of a frozen V^M moves nothing
    return relevant


def reference_vm(task, variant: str, algo: str = "ppo", source: str = "reference") -> "str | None":
    """The file name of the reference V^M for ``task``, an MBB ``variant`` and ``algo`` (None if none was
    recovered); ``source="reference-grid"``: the raw grid for every algorithm."""
    return REFERENCE_VM.get((family(task), variant.split("-")[0], "td3" if source == "reference-grid" else algo))


def suffix(protocol: str, options: dict, algo: str = "ppo", variant: str = "baseline") -> str:
    """The cell-name suffix: '' for ``fair``, ``-paper``, plus ``-o<hash6>`` of the :func:`effective`
    options when there are any."""
    options = effective(protocol, options, algo, variant)
    if not options:
        return "" if protocol == "fair" else f"-{protocol}"
    digest = hashlib.sha256(json.dumps(options, sort_keys=True).encode()).hexdigest()[:6]
    return f"-{protocol}-o{digest}"


def identity_options(resolved: dict, algo: str, variant: str) -> dict:
    """The resolved options a cell's identity counts: those that can change the arm
    (:func:`relevant_options`), less an option of :data:`LATER` at the value earlier runs had (their
    ``config.json`` does not record it)."""
    relevant = relevant_options(algo, variant)
    return {k: v for k, v in resolved.items() if k in relevant and not (k in LATER and v == LATER[k])}
