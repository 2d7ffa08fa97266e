"""The reference code's car V^M imported as suite artifacts (mbb_suite.value.reference), the D6 guard
for artifacts that discount per backup, and the VI option ``[vi] discount_per_backup``."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from mbb_suite import cli, vi, value
from mbb_suite import task as task_lib
from mbb_suite.paths import data_dir
from mbb_suite.task import TaskError
from mbb_suite.value import fit as fit_lib
from mbb_suite.value import reference

BASE = data_dir("baselines")
REF_GRID = BASE / "vi_car_reference.npz"
REF_MLP = BASE / "vm_vi_car_reference.pt"
GAMMA = 0.998
TINY = (9, 9, 6)          # a small car grid: a solve takes well under a second


@pytest.fixture(scope="module")
def car():
    return task_lib.load("car")


@pytest.fixture(scope="module")
def samples():
    return reference.read_samples(reference.verify_sources(keys=("samples",))["samples"])


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """``mbb-suite import-reference`` run again into a temporary folder (renders the 50,000 rays)."""
    out = tmp_path_factory.mktemp("reference")
    assert cli.main(["import-reference", "--out-dir", str(out)]) == 0
    return out


# --- the shipped files ------------------------------------------------------------------------------

def test_shipped_reference_files_and_artifacts_verify():
    files = reference.verify_sources()
    assert sorted(p.name for p in files.values()) == sorted(s["file"] for s in reference.SOURCES.values())
    assert sum(p.stat().st_size for p in (BASE / "reference").iterdir()) < 3_000_000     # a few MB at most
    assert (BASE / "reference" / "README.md").is_file()
    with warnings.catch_warnings():
        warnings.simplefilter("error")                     # no "no payload checksum" warning
        for path in (REF_GRID, REF_MLP):
            assert value.read_metadata(path)[vi.CHECKSUM_KEY], path


def test_an_edited_reference_file_is_refused(tmp_path):
    for s in reference.SOURCES.values():
        (tmp_path / s["file"]).write_bytes((BASE / "reference" / s["file"]).read_bytes())
    raw = bytearray((tmp_path / "car_vm_vi_weights.npz").read_bytes())
    raw[-100] ^= 1
    (tmp_path / "car_vm_vi_weights.npz").write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="car_vm_vi_weights.npz: checksum mismatch"):
        reference.verify_sources(tmp_path)


def test_the_import_reproduces_the_shipped_artifacts(fresh):
    new, old = vi.load(fresh / reference.OUTPUTS["grid"], "car", None), vi.load(REF_GRID, "car", None)
    np.testing.assert_array_equal(new.values, old.values)
    np.testing.assert_array_equal(new.events, old.events)
    a, b = value.load(fresh / reference.OUTPUTS["vi_mlp"]), value.load(REF_MLP)
    for (name, x), (_, y) in zip(sorted(a.model.state_dict().items()), sorted(b.model.state_dict().items())):
        assert torch.equal(x, y), name
    # the fit's numbers come from the network's float32 forward pass, whose last bits depend on the
    # CPU's matmul kernels (bit-equal weights gave r2 0.95237819686 here, 0.95237819812 where the
    # artifact was built): equal to float32 rounding, the counts and texts exactly
    for key in ("fit", "vm_start"):
        for field, x in b.metadata[key].items():
            y = a.metadata[key][field]
            assert y == (pytest.approx(x, rel=1e-6) if isinstance(x, float) else x), (key, field)
        assert a.metadata[key].keys() == b.metadata[key].keys()
    # a shipped artifact is only replaced with --force
    assert cli.main(["import-reference", "--out-dir", str(BASE)]) == 2


# --- the grid -----------------------------------------------------------------------------------------

def test_grid_reproduces_the_training_labels_and_is_not_periodic(car, samples):
    result = vi.load(REF_GRID, car, None)
    raw = np.load(BASE / "reference" / "car_vi_boltzmann_angle.npy")
    np.testing.assert_array_equal(result.values, raw)
    assert result.grid.periodic == (False, False, False) and result.grid.size == (25, 25, 9)
    np.testing.assert_allclose(result.axes[2], np.linspace(-np.pi, np.pi, 9))
    states, labels = samples
    assert len(labels) == 50_000
    assert np.abs(result.value(states) - labels).max() < 1e-9
    # theta = -pi and theta = pi are two nodes with their own values (no wrap-around)
    node = np.array([[2.0834, -2.9166, -np.pi], [2.0834, -2.9166, np.pi]])
    v = result.value(node)
    assert v[0] != v[1]
    # the node events (this suite's sets at the reference's 0.2 m margin) are the grid's terminal values
    assert result.metadata["events_match_values"]
    assert set(result.values[result.events == vi.GOAL].tolist()) == {1000.0}
    assert set(result.values[result.events == vi.COLLISION].tolist()) == {-400.0}
    vm = value.load(REF_GRID, task=car, gamma=GAMMA, discount_override=True)
    assert isinstance(vm, value.GridValue)
    assert 30.0 < vm.metadata["vm_start"]["mean"] < 60.0


# --- the network --------------------------------------------------------------------------------------

def test_mlp_is_the_reference_network_with_the_stored_standardisation(car):
    vm = value.load(REF_MLP, task=car, gamma=GAMMA, discount_override=True)
    weights = reference.load_weights(BASE / "reference" / "car_vm_vi_weights.npz")
    mean, std = vm.model.obs_mean.numpy().astype(np.float64), vm.model.obs_std.numpy().astype(np.float64)
    np.testing.assert_allclose(mean, vm.metadata["standardisation"]["mean"], rtol=1e-6)
    np.testing.assert_allclose(std, vm.metadata["standardisation"]["std"], rtol=1e-6)
    rng = np.random.default_rng(0)
    obs = np.column_stack([rng.uniform(-4.5, 4.5, (400, 2)), rng.uniform(-np.pi, np.pi, 400),
                           rng.uniform(0.0, 30.0, (400, 8))]).astype(np.float32)   # far rays: the clip at 5 acts
    np.testing.assert_allclose(vm.predict(obs), reference.numpy_forward(weights, obs, mean, std), atol=2e-3)
    assert np.any(np.abs((obs - mean) / std) > 5)


def test_mlp_standardisation_and_r2_from_the_rendered_training_states(car, samples, fresh):
    states, labels = samples
    obs, contact = reference.render_all(car, states)
    vm = value.load(fresh / reference.OUTPUTS["vi_mlp"])
    np.testing.assert_allclose(vm.model.obs_mean.numpy(), obs.astype(np.float64).mean(axis=0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(vm.model.obs_std.numpy(), obs.astype(np.float64).std(axis=0, ddof=1), rtol=1e-5)
    pred = vm.predict(obs)
    r2 = 1.0 - np.mean((pred - labels) ** 2) / np.var(labels)
    assert r2 == pytest.approx(vm.metadata["fit"]["r2"], abs=1e-9) and r2 > 0.94
    assert int(contact.sum()) == vm.metadata["fit"]["n_contact"] < 2500
    assert 30.0 < vm.metadata["vm_start"]["mean"] < 70.0


# --- metadata -----------------------------------------------------------------------------------------

def test_metadata_records_source_provenance_task_and_the_override(car):
    for path, key in ((REF_GRID, "grid"), (REF_MLP, "weights")):
        m = value.read_metadata(path)
        assert m["source"] == "reference" and m["task"] == "car"
        assert m["model_hash"] == car.model_hash and m["value_hash"] == car.value_hash
        assert task_lib.loads(m["task_toml"]).hash == car.hash
        assert m["gamma"] == GAMMA and m["discount_per_backup"] == 0.93 and m["vi_dt"] == 0.6
        assert m["discount_override"] is True and m["dt"] == car.dt
        prov = m["provenance"] if key == "grid" else m["provenance"][key]
        assert prov["repo"] == "SFU-MARS/SL_optCtrl" and prov["path"] and prov["blob"]
        for phrase in ("omega in [-1, 1]", "one Euler step", "margin 0.2", "4.8", "[90, 135]", "not periodic"):
            assert phrase in m["note"], phrase
        assert m["vm_start"]["n"] == 1000
    grid = value.read_metadata(REF_GRID)
    assert grid["provenance"]["blob"] == "cb3a853" and grid["settings"]["discount_per_backup"] == 0.93
    assert grid["labels_max_abs_diff"] < 1e-9
    mlp = value.read_metadata(REF_MLP)
    assert mlp["provenance"]["weights"]["blob"] == "ab7e537" and mlp["provenance"]["samples"]["blob"] == "342f157"
    assert mlp["standardisation"]["ddof"] == 1 and mlp["standardisation"]["rows"] == 50_000


# --- the D6 guard -------------------------------------------------------------------------------------

def test_d6_guard_refuses_with_gamma_unless_discount_override(car):
    for path in (REF_GRID, REF_MLP):
        with pytest.raises(ValueError, match=r"'discount_per_backup': artifact discounts 0.93 per 0.6 s backup, not "
                                             r"gamma per step \(D6 overridden\); pass discount_override=True"):
            value.load(path, task=car, gamma=GAMMA)
        value.load(path)                                   # no gamma: loads
        value.load(path, task="car")
        value.load(path, task="car_v0", gamma=GAMMA, discount_override=True)   # what the runner's paper protocol calls
        with pytest.raises(ValueError, match="'gamma'"):                      # still the gamma it is meant for
            value.load(path, task=car, gamma=0.99, discount_override=True)
    with pytest.raises(ValueError, match="'discount_per_backup'"):
        vi.load(REF_GRID, car, GAMMA)
    vi.load(REF_GRID, car, GAMMA, discount_override=True)
    vi.load(REF_GRID, car, None)
    # artifacts that follow D6 load as before, with or without the keyword
    for path in (BASE / "vi_car.npz", BASE / "vm_vi_car.pt"):
        value.load(path, task=car, gamma=GAMMA)
        value.load(path, task=car, gamma=GAMMA, discount_override=True)


# --- [vi] discount_per_backup -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def overridden(car):
    """A tiny car VI solved with discount_per_backup = 0.93 from the task file key (--set)."""
    task = task_lib.load("car", ["vi.discount_per_backup=0.93"])
    return task, vi.solve(task, gamma=GAMMA, grid_size=TINY, progress=False)


def test_discount_per_backup_equals_the_matching_gamma_and_is_recorded(car, overridden):
    task, result = overridden
    settings = vi.read_settings(task, TINY)
    assert settings.discount_per_backup == 0.93 and vi.read_settings(car).discount_per_backup is None
    assert task.model_hash == car.model_hash                  # [vi] is a solver table: outside the task hash
    dt, vi_dt = car.dt, settings.dt
    same = vi.solve(car, gamma=0.93 ** (dt / vi_dt), grid_size=TINY, progress=False)   # gamma^(vi_dt/dt) = 0.93
    np.testing.assert_allclose(result.values, same.values, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(result.events, same.events)
    d6 = vi.solve(car, gamma=GAMMA, grid_size=TINY, progress=False)       # 0.998^12 = 0.976 per backup
    free = result.events == vi.NONE
    assert np.all(result.values[free] <= d6.values[free] + 1e-9)
    assert result.values[free].mean() < d6.values[free].mean() - 20
    m = result.metadata
    assert m["discount_override"] is True and m["discount_per_backup"] == 0.93 and m["gamma"] == GAMMA
    assert m["settings"]["discount_per_backup"] == 0.93 and m["converged"]
    assert "discount_override" not in same.metadata and same.settings.discount_per_backup is None
    assert vi.bellman_residual(result, car) < settings.tolerance       # the residual uses the same discount
    policy = vi.greedy_policy(result, car)
    assert policy(np.zeros((3, 11))).shape == (3, 2)


def test_an_overridden_vi_artifact_validates_against_car_behind_the_guard(tmp_path, car, overridden):
    _, result = overridden
    path = vi.save(result, tmp_path / "vi_car_0.93.npz")
    with pytest.raises(ValueError, match="'discount_per_backup': artifact discounts 0.93 per 0.6 s backup"):
        vi.load(path, car, GAMMA)
    loaded = vi.load(path, car, GAMMA, discount_override=True)           # model_hash of tasks/car.toml
    assert loaded.settings.discount_per_backup == 0.93
    value.load(path, task="car", gamma=GAMMA, discount_override=True)
    # mbb-suite fit needs --discount-override for it, and the network records the override
    with pytest.raises(ValueError, match="'discount_per_backup'"):
        fit_lib.fit("car", "vi", tmp_path / "vm.pt", vi_path=path, n=60, epochs=1, progress=False)
    out, _ = fit_lib.fit("car", "vi", tmp_path / "vm.pt", vi_path=path, n=60, epochs=1, progress=False,
                         discount_override=True)
    m = value.read_metadata(out)
    assert m["discount_override"] is True and m["discount_per_backup"] == 0.93 and m["vi_dt"] == 0.6
    with pytest.raises(ValueError, match="'discount_per_backup'"):
        value.load(out, task="car", gamma=GAMMA)


def test_cli_vi_with_set_discount_per_backup_writes_an_overridden_artifact(tmp_path, capsys):
    out = tmp_path / "vi.npz"
    assert cli.main(["vi", "--task", "car", "--set", "vi.discount_per_backup=0.93", "--grid", "9,9,6",
                     "--out", str(out), "--quiet"]) == 0
    assert "discount 0.93 per backup (D6 overridden)" in capsys.readouterr().out
    m = value.read_metadata(out)
    assert m["discount_override"] is True and m["discount_per_backup"] == 0.93
    assert cli.main(["vi", "--task", "car", "--set", "vi.discount_per_backup=0", "--out", str(out), "--quiet"]) == 2
    assert "'vi.discount_per_backup'" in capsys.readouterr().err


@pytest.mark.parametrize("bad", ["0", "-0.5", "1.5", "abc", "true", "[0.9]", "inf"])
def test_bad_discount_per_backup_is_refused_naming_the_field(bad):
    task = task_lib.load("car", [f"vi.discount_per_backup={bad}"])
    with pytest.raises(TaskError, match=r"field 'vi\.discount_per_backup'"):
        vi.read_settings(task)


def test_discount_per_backup_of_one_is_allowed():
    assert vi.read_settings(task_lib.load("car", ["vi.discount_per_backup=1.0"])).discount_per_backup == 1.0
