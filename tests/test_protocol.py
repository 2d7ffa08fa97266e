"""The training protocols (mbb_suite.rl.protocol): each option changes exactly what it says."""

import json

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from mbb_suite import task as task_lib
from mbb_suite.io.checks import UserError
from mbb_suite.experiments import runner
from mbb_suite.experiments.runner import RunConfig
from mbb_suite.rl import protocol
from mbb_suite.rl.common import RunningNormFeatures, StandardisedFeatures, TaskScaledFeatures, TimeoutAsTruncation

SMALL = {"n_steps": 128, "batch_size": 64}


def _model(variant="baseline", proto="fair", options=None, task="car", algo="ppo", overrides=SMALL, seed=0):
    cfg = RunConfig(task=task, algo=algo, variant=variant, lam=0.95, seed=seed, protocol=proto,
                    protocol_options=options or {}, overrides=dict(overrides))
    spec = runner.resolve(cfg)
    return runner.build_model(spec, runner.make_env(spec)), cfg, spec.task


def _steps_counter(model):
    counter = {"n": 0}
    step = model.policy.optimizer.step

    def counted(*args, **kwargs):
        counter["n"] += 1
        return step(*args, **kwargs)

    model.policy.optimizer.step = counted
    return counter


def test_protocols_resolve_per_task_and_refuse_bad_options():
    car, quad, trap = (task_lib.load(n) for n in ("car", "quadrotor", "trap_goal"))
    assert protocol.resolve("fair", {}, car) == {**protocol.FAIR, "kl_stop": None}
    paper = protocol.resolve("paper", {}, car)
    assert paper["kl_stop"] == 0.5 and paper["vm_source"] == "reference" and paper["forced_reset"]
    assert protocol.resolve("paper", {}, quad)["kl_stop"] == 0.015
    assert protocol.resolve("paper", {}, trap)["kl_stop"] == 0.05
    assert protocol.resolve("paper", {}, quad)["vm_source"] == "suite"   # no reference V^M recovered
    assert protocol.resolve("fair", {"kl_stop": 0.2}, car)["kl_stop"] == 0.2
    for options, word in [({"kl": 1}, "'kl' is unknown"), ({"kl_stop": -1}, "kl_stop"),
                          ({"forced_reset": "yes"}, "forced_reset"), ({"normalisation": "none"}, "normalisation"),
                          ({"vf_coef": 0}, "vf_coef")]:
        with pytest.raises(UserError, match=word):
            RunConfig(task="car", protocol_options=options)
    with pytest.raises(UserError, match="unknown protocol 'papr'"):
        RunConfig(task="car", protocol="papr")


def test_cell_names_carry_the_protocol():
    assert RunConfig(task="car", lam=0.95).resolve().cell == "ppo-baseline-lam0.95"
    assert RunConfig(task="car", lam=0.95, protocol="paper").resolve().cell == "ppo-baseline-lam0.95-paper"
    a = RunConfig(task="car", protocol="paper", protocol_options={"kl_stop": "none"}).resolve().cell
    b = RunConfig(task="car", protocol="paper", protocol_options={"forced_reset": False}).resolve().cell
    assert a.startswith("ppo-baseline-lam1-paper-o") and a != b
    # options that cannot change an arm do not split its cells: the baseline has no V^M, a frozen V^M
    # no value loss, and an option at the protocol's own value is no change
    assert RunConfig(task="car", protocol_options={"vm_source": "reference"}).resolve().cell == "ppo-baseline-lam1"
    assert RunConfig(task="car", variant="vi-fixed", protocol_options={"vf_coef": 1.0}).resolve().cell == "ppo-vi-fixed-lam1"
    assert RunConfig(task="car", protocol="paper", protocol_options={"kl_stop": "auto"}).resolve().cell == "ppo-baseline-lam1-paper"
    assert RunConfig(task="car", variant="vi-fixed", protocol_options={"vm_source": "reference"}).resolve().cell.startswith(
        "ppo-vi-fixed-lam1-fair-o")


def test_fair_update_is_sb3s_ppo_update_bit_for_bit():
    ours, _, _ = _model("baseline")      # building a model seeds every generator: build, then learn
    ours.learn(256)
    sb3, _, _ = _model("baseline")
    sb3._update = lambda: PPO.train(sb3)   # SB3's own update on the same rollouts
    sb3.learn(256)
    for (name, a), (_, b) in zip(ours.policy.state_dict().items(), sb3.policy.state_dict().items()):
        assert torch.equal(a, b), name


def test_kl_stop_skips_the_rest_of_each_epoch():
    free, _, _ = _model("baseline", options={"kl_stop": 1e9})
    n_free = _steps_counter(free)
    free.learn(128)
    assert n_free["n"] == 10 * 2 and free.epochs_stopped == [0]     # 10 epochs x 2 minibatches
    tight, _, _ = _model("baseline", options={"kl_stop": 1e-12})
    n_tight = _steps_counter(tight)
    tight.learn(128)
    # epoch 1: the first minibatch is at KL 0 and steps, the second is past the threshold and the epoch
    # ends; every later epoch starts past it: one step in all, ten epochs cut short
    assert n_tight["n"] == 1 and tight.epochs_stopped == [10]


def test_the_kl_stops_of_a_saved_model_are_read_without_loading_it(tmp_path):
    from mbb_suite.rl.ppo import MBBPPO

    tight, _, _ = _model("baseline", options={"kl_stop": 1e-12})
    tight.learn(256)                                     # two updates, each with ten epochs cut short
    tight.save(tmp_path / "tight.zip")
    assert MBBPPO.saved_kl_stops(tmp_path / "tight.zip") == [10, 10]
    free, _, _ = _model("baseline")                      # fair: no KL stop at all
    free.learn(128)
    free.save(tmp_path / "free.zip")
    assert MBBPPO.saved_kl_stops(tmp_path / "free.zip") is None


def test_a2c_objective_is_the_score_function():
    one = {"n_steps": 128, "batch_size": 128, "n_epochs": 1}
    clip, _, _ = _model("vi-fixed", overrides=one)
    clip.learn(128)
    pg, _, _ = _model("vi-fixed", options={"policy_loss": "pg"}, overrides=one)
    pg.learn(128)
    # at ratio 1 the clipped surrogate's gradient is the score function's: one step leaves equal weights
    for (name, a), (_, b) in zip(clip.policy.state_dict().items(), pg.policy.state_dict().items()):
        assert torch.allclose(a, b, atol=1e-6), name
    many = {"n_steps": 128, "batch_size": 32, "n_epochs": 10, "learning_rate": 3e-2}
    clip, _, _ = _model("vi-fixed", overrides=many)
    clip.learn(128)
    pg, _, _ = _model("vi-fixed", options={"policy_loss": "pg"}, overrides=many)
    pg.learn(128)
    assert not torch.allclose(clip.policy.log_std, pg.policy.log_std)   # no ratio, no clipping afterwards


class _ResetLog(TimeoutAsTruncation.__base__):
    """Records every reset's options and the env's step counter before and after it."""

    def __init__(self, env):
        super().__init__(env)
        self.log = []

    def reset(self, **kwargs):
        before = self.env.unwrapped._steps
        out = self.env.reset(**kwargs)
        options = kwargs.get("options") or {}
        self.log.append(("keep_step_count" in options, options.get("keep_step_count"), before,
                         self.env.unwrapped._steps))
        return out


@pytest.mark.parametrize("forced", [False, True, "fresh"])
def test_forced_reset_at_the_cut_keeps_the_step_counter(forced, monkeypatch):
    """``true`` (the reference): reset at each cut, the counter carried over; ``"fresh"``: restarted."""
    made = []
    make = runner.envs.make

    def logged(task, *a, **k):
        env = _ResetLog(make(task, *a, **k))
        made.append(env)
        return env

    monkeypatch.setattr(runner.envs, "make", logged)
    model, _, _ = _model("baseline", options={"forced_reset": forced})
    model.learn(3 * 128)
    forced_resets = [entry[1:] for entry in made[-1].log if entry[0]]
    if not forced:
        assert forced_resets == []
        return
    assert len(forced_resets) == 2                       # at the cuts before rollouts 2 and 3
    for keep, before, after in forced_resets:
        assert before > 0 and keep is (forced is True)
        assert after == (before if forced is True else 0)   # the new episode keeps the counter, or not


def test_env_reset_can_keep_the_step_count():
    env = runner.envs.make(task_lib.load("car", ["timing.max_steps=6"]))
    env.reset(seed=0)
    for _ in range(4):
        env.step(np.zeros(2))
    env.reset(seed=1, options={"keep_step_count": True})
    assert env.unwrapped._steps == 4
    events = []
    for _ in range(2):
        events.append(env.step(np.zeros(2))[4]["event"])
    assert events[-1] == "timeout"                       # 4 + 2 = the step limit
    env.reset(seed=2)
    assert env.unwrapped._steps == 0


def test_per_arm_normalisation():
    fair_base, _, _ = _model("baseline")
    fair_mbb, _, _ = _model("vi-fixed")
    assert isinstance(fair_base.policy.features_extractor, TaskScaledFeatures)
    assert isinstance(fair_mbb.policy.features_extractor, TaskScaledFeatures)
    suite_vm = {"vm_source": "suite"}
    mbb, _, _ = _model("vi-fixed", "paper", suite_vm)
    extractor = mbb.policy.features_extractor
    assert isinstance(extractor, StandardisedFeatures)    # the V^M network's own standardisation
    network = mbb.value_model.model
    assert torch.equal(extractor.mean, network.obs_mean) and torch.equal(extractor.std, network.obs_std)
    base, _, _ = _model("baseline", "paper", suite_vm)
    running = base.policy.features_extractor
    assert isinstance(running, RunningNormFeatures)
    mean, std = running.statistics()
    assert torch.all(mean == 0) and torch.allclose(std, torch.ones_like(std))   # Baselines' initial state
    base.learn(128)
    obs = base.rollout_buffer.observations.reshape(-1, base.observation_space.shape[0]).astype(np.float64)
    mean, std = running.statistics()
    expected_mean = obs.sum(0) / (len(obs) + 1e-2)
    assert np.allclose(mean.numpy(), expected_mean, rtol=1e-5, atol=1e-5)
    var = (obs ** 2).sum(0) / (len(obs) + 1e-2) + 1e-2 / (len(obs) + 1e-2) - expected_mean ** 2
    assert np.allclose(std.numpy(), np.sqrt(np.maximum(var, 0.01)), rtol=1e-4)
    x = torch.as_tensor(obs[:5], dtype=torch.float32)
    assert torch.all(running(x).abs() <= 5.0)


def test_running_normaliser_restarts_each_update_at_ratio_one():
    model, _, _ = _model("baseline", "paper", {"vm_source": "suite", "kl_stop": 1e-12})
    n = _steps_counter(model)
    model.learn(128)
    # KL 0 at the first minibatch only if the old policy was re-evaluated after the normaliser update
    assert n["n"] == 1


def test_vf_coef_and_td3_settings_follow_the_protocol():
    assert _model("baseline")[0].vf_coef == 0.5
    assert _model("baseline", "paper", {"vm_source": "suite"})[0].vf_coef == 1.0
    fast = {"learning_starts": 10_000, "buffer_size": 1000}
    assert _model("baseline", algo="td3", overrides=fast)[0].learning_rate == 1e-3
    assert _model("baseline", "paper", algo="td3", overrides=fast)[0].learning_rate == 3e-4


@pytest.mark.parametrize("timeout", ["terminal", "truncation"])
def test_td3_step_limit_as_truncation_is_bootstrapped(timeout):
    cfg = RunConfig(task="car", task_set=("timing.max_steps=5",), algo="td3", protocol_options={"td3_timeout": timeout},
                    overrides={"learning_starts": 10_000, "buffer_size": 1000})
    spec = runner.resolve(cfg)
    model = runner.build_model(spec, runner.make_env(spec))
    model.learn(60)
    buffer = model.replay_buffer
    timeouts, dones = buffer.timeouts[:buffer.pos, 0], buffer.dones[:buffer.pos, 0]
    if timeout == "terminal":
        assert timeouts.sum() == 0 and dones.sum() >= 1
    else:
        assert timeouts.sum() >= 1 and np.all(dones[timeouts > 0] == 1)   # done, but bootstrapped


def test_config_json_records_the_resolved_protocol(tmp_path):
    cfg = RunConfig(task="car", variant="baseline", timesteps=128, out=str(tmp_path), protocol="paper",
                    protocol_options={"vm_source": "suite"}, overrides=SMALL, eval_every=128, eval_episodes=1)
    run_dir = runner.train(cfg, progress="none")
    assert run_dir.parent.name == "ppo-baseline-lam1-paper"   # vm_source cannot change a baseline
    config = json.loads((run_dir / "config.json").read_text())
    assert config["protocol"]["name"] == "paper" and config["protocol"]["options"] == {"vm_source": "suite"}
    assert config["protocol"]["resolved"]["kl_stop"] == 0.5 and config["protocol"]["resolved"]["forced_reset"]


def test_option_flags_parse_as_toml_values():
    assert runner.parse_options(["kl_stop=0.5", "forced_reset=true", "normalisation=per-arm"]) == {
        "kl_stop": 0.5, "forced_reset": True, "normalisation": "per-arm"}
    with pytest.raises(UserError, match="KEY=VALUE"):
        runner.parse_options(["kl_stop"])


def test_the_ghost_critic_is_fitted_where_something_reads_it():
    assert not RunConfig(task="car", variant="vi-fixed").wants_ghost                 # ~25 % of an MBB cell saved
    assert RunConfig(task="car", variant="vi-fixed", replay_every=5).wants_ghost       # V^pi along replayed paths
    assert RunConfig(task="car", variant="vi-fixed", snapshot_iterations=(20,)).wants_ghost   # fig5
    assert RunConfig(task="car", variant="vi-fixed", gradient_probe=True, ghost_critic=False).wants_ghost   # fig6
    assert RunConfig(task="car", variant="vi-fixed", ghost_critic=True).wants_ghost


def test_loading_a_value_network_leaves_the_random_stream_alone():
    from mbb_suite import value
    from mbb_suite.paths import data_dir

    torch.manual_seed(3)
    expected = torch.rand(3)
    torch.manual_seed(3)
    value.load(data_dir("baselines") / "vm_vi_car.pt")
    assert torch.equal(torch.rand(3), expected)   # a baseline cell's recordings load V^M: same training


def test_vm_source_picks_the_reference_v_m_where_one_was_recovered():
    from pathlib import Path

    def vm(task, variant="vi-fixed", algo="ppo", proto="paper", options=None):
        cfg = RunConfig(task=task, algo=algo, variant=variant, protocol=proto, protocol_options=options or {})
        return Path(runner.resolve(cfg).vm_path).name

    assert vm("car") == "vm_vi_car_reference.pt"                     # PPO: the network the paper's runs loaded
    assert vm("car", algo="td3") == "vi_car_reference.npz"           # TD3: the raw grid, as the reference's TD3
    assert vm("car", options={"vm_source": "reference-grid"}) == "vi_car_reference.npz"
    assert vm("car", proto="fair") == "vm_vi_car.pt"                 # the suite's (D6)
    assert vm("car", options={"vm_source": "suite"}) == "vm_vi_car.pt"
    assert vm("car", "mpc-fixed") == "vm_mpc_car.pt"                 # no reference MPC V^M: the suite's
    assert vm("quadrotor", "mpc-fixed") == "vm_mpc_quadrotor.pt"     # none recovered for the quadrotor
    model, _, _ = _model("vi-fixed", "paper")
    assert model.value_model.metadata["discount_override"] and model.value_model.metadata["source"] == "reference"


def test_vm_clip_clamps_v_m_to_the_returns_the_task_allows():
    from mbb_suite import value

    quad = task_lib.load("quadrotor")
    assert value.return_range(quad) == (-800.0, 1000.0)          # tilt -800, goal +1000 (timeout 0)
    assert value.return_range("car") == (-400.0, 1000.0)
    with pytest.raises(UserError, match="vm_clip"):
        RunConfig(task="car", protocol_options={"vm_clip": "labels"})
    plain, _, _ = _model("mpc-fixed", task="quadrotor")
    clipped, _, _ = _model("mpc-fixed", options={"vm_clip": "returns"}, task="quadrotor")
    assert isinstance(clipped.value_model, value.ClippedValue) and clipped.value_model.metadata["clip"] == [-800, 1000]
    # the same network inside: the policy's input standardisation still finds it
    assert clipped.value_model.model is not plain.value_model.model
    assert torch.equal(clipped.value_model.model.obs_mean, plain.value_model.model.obs_mean)
    # near the goal this network predicts more than any return (the reason for the option)
    rng = np.random.default_rng(0)
    obs = np.array([clipped.env.observation_space.sample() for _ in range(256)], dtype=np.float32)
    obs[:, :2] = rng.uniform([2.0, 7.0], [5.0, 9.5], size=(256, 2))
    x = torch.as_tensor(obs)
    raw, cut = plain.policy.predict_values(x), clipped.policy.predict_values(x)
    assert raw.max() > 1000 and cut.max() <= 1000 and cut.min() >= -800
    inside = (raw >= -800) & (raw <= 1000)
    assert inside.any() and torch.equal(raw[inside], cut[inside])   # unchanged where it is a return
    assert torch.equal(cut, raw.clamp(-800, 1000))


def test_vm_clip_splits_only_mbb_cells_and_leaves_earlier_identities():
    from mbb_suite.experiments import spec as spec_lib

    assert RunConfig(task="quadrotor", protocol_options={"vm_clip": "returns"}).resolve().cell == "ppo-baseline-lam1"
    assert RunConfig(task="quadrotor", variant="mpc-fixed", protocol_options={"vm_clip": "returns"}).resolve().cell.startswith(
        "ppo-mpc-fixed-lam1-fair-o")
    resolved = protocol.resolve("fair", {}, task_lib.load("car"))
    before = {k: v for k, v in resolved.items() if k != "vm_clip"}   # a run recorded before the option existed
    args = ("h", "v", 1000, {"gamma": 0.998})
    assert spec_lib.identity_digest(*args, resolved, "ppo", "vi-fixed") == spec_lib.identity_digest(*args, before, "ppo", "vi-fixed")
    assert spec_lib.identity_digest(*args, {**resolved, "vm_clip": "returns"}, "ppo", "vi-fixed") != \
        spec_lib.identity_digest(*args, resolved, "ppo", "vi-fixed")


def test_vm_clip_clamps_td3s_v_m_target():
    from mbb_suite import value

    fast = {"learning_starts": 10_000, "buffer_size": 1000}
    model, _, _ = _model("vi-fixed", options={"vm_clip": "returns"}, task="quadrotor", algo="td3", overrides=fast)
    assert isinstance(model.value_model, value.ClippedValue)
    obs = torch.as_tensor(np.array([model.observation_space.sample() for _ in range(64)], dtype=np.float32))
    actions = torch.zeros((64, 2))
    (target, *_) = model.policy.critic_target(obs, actions)
    assert torch.equal(target, model.value_model.inner(obs).clamp(-800, 1000))
