"""A cell resolved once (``CellSpec``) and its provenance: the folder and identity say what trained, and
config.json records the values training used."""

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest

from mbb_suite.experiments import runner, spec as spec_lib
from mbb_suite.experiments.spec import CellSpec, RunConfig, from_config, resolve
from mbb_suite.paths import data_dir

QUICK = {"n_steps": 128, "batch_size": 64, "n_epochs": 1}
ROOT = Path(__file__).resolve().parents[1]


def _cfg(tmp_path, **kw):
    base = dict(task="car", variant="baseline", lam=0.95, seed=0, timesteps=128, out=str(tmp_path / "r"),
                eval_every=128, eval_episodes=1, checkpoint_every=128, overrides=dict(QUICK))
    return RunConfig(**{**base, **kw})


@pytest.mark.parametrize("kw", [dict(), dict(variant="vi-fixed", protocol="paper"),
                                dict(algo="td3", variant="vi-fixed", protocol_options={"td3_lr": 5e-4}),
                                dict(task_set=("timing.max_steps=50",), variant="mpc-fixed")])
def test_resolving_twice_gives_equal_specs_and_the_spec_is_frozen(tmp_path, kw):
    cfg = _cfg(tmp_path, **kw)
    a, b = resolve(cfg), resolve(cfg)
    assert isinstance(a, CellSpec) and a == b and a.identity == b.identity and a.run_dir == b.run_dir
    with pytest.raises(AttributeError):
        a.identity = "x"
    cfg.overrides["n_epochs"] = 3          # the request changed after resolving: the spec did not
    assert a.hyperparameters["n_epochs"] == 1 and a.run.overrides["n_epochs"] == 1


def test_a_spec_round_trips_through_config_json(tmp_path):
    cfg = _cfg(tmp_path, variant="vi-fixed", protocol="paper", protocol_options={"forced_reset": "fresh"})
    spec = resolve(cfg)
    run_dir = runner.train(spec, progress="none")
    config = json.loads((run_dir / "config.json").read_text())
    assert {k: v for k, v in config.items() if k != "versions"} == json.loads(json.dumps(spec.to_config(), default=str))
    assert from_config(config) == spec
    assert config["identity"] == spec.identity == spec_lib.recorded_identity(run_dir)
    moved = from_config(config, out=tmp_path / "elsewhere")
    assert moved.identity == spec.identity and moved.run_dir == tmp_path / "elsewhere" / spec.run_dir.relative_to(cfg.out)


def test_an_override_reaches_training_and_the_identity_alike(tmp_path):
    plain = resolve(_cfg(tmp_path))
    more = resolve(_cfg(tmp_path, overrides={**QUICK, "n_epochs": 2, "learning_rate": 1e-4}))
    assert more.identity != plain.identity
    assert more.hyperparameters["n_epochs"] == 2 and more.hyperparameters["learning_rate"] == 1e-4
    model = runner.build_model(more, runner.make_env(more))
    assert model.n_epochs == 2 and model.learning_rate == 1e-4
    budget = resolve(_cfg(tmp_path, timesteps=None, overrides={**QUICK, "n_timesteps": 256}))
    assert budget.total_timesteps == 256 == budget.hyperparameters["n_timesteps"]


def _ppo_values(model) -> dict:
    return {"gae_lambda": model.gae_lambda, "vf_coef": model.vf_coef, "learning_rate": model.learning_rate,
            "clip_range": model.clip_range(1.0), "n_steps": model.n_steps, "gamma": model.gamma,
            "batch_size": model.batch_size, "n_epochs": model.n_epochs, "ent_coef": model.ent_coef,
            "max_grad_norm": model.policy.optimizer.max_grad_norm}


def _td3_values(model) -> dict:
    return {"learning_rate": model.learning_rate, "gamma": model.gamma, "buffer_size": model.buffer_size,
            "batch_size": model.batch_size, "tau": model.tau, "policy_delay": model.policy_delay,
            "target_policy_noise": model.target_policy_noise, "target_noise_clip": model.target_noise_clip,
            "learning_starts": model.learning_starts, "train_freq": model.train_freq.frequency,
            "gradient_steps": model.gradient_steps}


@pytest.mark.parametrize("protocol", ["fair", "paper"])
@pytest.mark.parametrize("algo,variant", [("ppo", "baseline"), ("ppo", "vi-update"), ("td3", "vi-fixed")])
def test_config_json_records_the_values_the_live_model_uses(tmp_path, protocol, algo, variant):
    overrides = dict(QUICK) if algo == "ppo" else {"buffer_size": 1000}
    spec = resolve(_cfg(tmp_path, algo=algo, variant=variant, protocol=protocol, overrides=overrides))
    model = runner.build_model(spec, runner.make_env(spec))
    live = _ppo_values(model) if algo == "ppo" else _td3_values(model)
    recorded = spec.to_config()["hyperparameters"]
    for key, value in live.items():
        assert math.isclose(float(recorded[key]), float(value)), (key, recorded[key], value)
    if algo == "ppo":   # λ and the protocol's value coefficient, not the YAML's 1.0 and 0.5
        assert recorded["gae_lambda"] == 0.95 and recorded["vf_coef"] == (1.0 if protocol == "paper" else 0.5)
    else:
        assert recorded["learning_rate"] == (3e-4 if protocol == "paper" else 1e-3)


def test_another_vm_trains_another_cell(tmp_path, capsys):
    first = _cfg(tmp_path, variant="vi-fixed")
    first_dir = runner.train(first, progress="none")
    default = resolve(first).vm_path
    same = replace(first, vm=default)   # the default artifact named explicitly: the same cell
    assert resolve(same).run_dir == first_dir and resolve(same).identity == resolve(first).identity
    other = replace(first, vm=str(data_dir("baselines") / "vm_mpc_car.pt"))
    spec = resolve(other)
    assert spec.run_dir != first_dir and spec.cell.startswith("ppo-vi-fixed-lam0.95-vm") and spec.identity != resolve(first).identity
    run_dir, trained = runner.run_cell(other, progress="none")
    assert trained and run_dir == spec.run_dir and (run_dir / "DONE").exists()
    assert json.loads((run_dir / "config.json").read_text())["vm"]["found_by"] == "--vm"


def test_a_task_file_with_other_content_under_a_registered_name_gets_its_own_folder(tmp_path):
    variant = tmp_path / "short.toml"
    variant.write_text('extends = "car"\n\n[timing]\nmax_steps = 200\n')
    spec = resolve(_cfg(tmp_path, task=str(variant)))
    assert spec.task.name == "car" and spec.task_folder == f"car-{spec.task.hash[:8]}"
    car = resolve(_cfg(tmp_path))
    assert car.task_folder == "car" and spec.run_dir != car.run_dir
    runner.train(car, progress="none")
    _, trained = runner.run_cell(spec, progress="none")
    assert trained
    same = tmp_path / "same.toml"              # a file that changes nothing is the registered task
    same.write_text('extends = "car"\n')
    assert resolve(_cfg(tmp_path, task=str(same))).run_dir == car.run_dir


def test_a_skipped_cell_says_what_it_reused_and_never_wrote(tmp_path, capsys):
    from mbb_suite import cli

    argv = ["train", "--task", "car", "--lam", "0.95", "--timesteps", "128", "--out", str(tmp_path),
            "--eval-every", "128", "--eval-episodes", "1"]
    assert cli.main(argv) == 0
    assert "wrote " in capsys.readouterr().out
    assert cli.main(argv) == 0
    out = capsys.readouterr().out
    spec = resolve(RunConfig(task="car", lam=0.95, timesteps=128, out=str(tmp_path), eval_every=128, eval_episodes=1))
    assert "wrote" not in out and "finished earlier, skipped: reused that cell" in out
    assert str(spec.run_dir) in out and spec.identity in out


def test_existing_identities_are_unchanged():
    """The committed study ledger's cells resolve to the identities it records (no retraining needed)."""
    from mbb_suite.experiments import ablations, ledger

    study = ablations.load_study(data_dir("baselines") / "ablations.toml")
    root = ablations.cells_root("R", False)
    recorded = ledger.read_ledger(ROOT / "docs" / "img" / "ablations" / "ablations_seeds.csv")
    specs = {ledger.ledger_cell(s, root): s.identity
             for per in ablations.cells(study, "R").values() for arm in per.values() for s in arm}
    assert recorded and all(specs.get(cell) == identity for cell, identity in recorded)


def test_only_the_resolver_reads_the_hyperparameter_budget_option_and_vm_helpers():
    """Nothing outside ``experiments/spec.py`` resolves a cell piecemeal."""
    helpers = ("_yaml_hyperparameters(", "_applied(", "_vm_path(", "protocol_lib.resolve(", "default_artifact(",
               "cell_hyperparameters(", "cell_budget(", "cell_vm_path(", "protocol_options(")
    offenders = []
    for path in (ROOT / "mbb_suite").rglob("*.py"):
        if path.name == "spec.py" and path.parent.name == "experiments":
            continue
        if path.parts[-2:] in (("value", "__init__.py"), ("rl", "protocol.py")):   # where they are defined
            continue
        if path.parts[-2:] == ("rl", "common.py"):   # model_vm: a replay's comparison V^M for a baseline run
            continue
        text = path.read_text()
        offenders += [f"{path.relative_to(ROOT)}: {h}" for h in helpers if h in text and "def " + h not in text]
    assert not offenders, offenders
