"""Artifacts: where the commands write by default, and payload checksums (mbb_suite.paths, value, vi)."""

from __future__ import annotations

import json
import shutil
import warnings
import zipfile

import numpy as np
import pytest
import torch

from mbb_suite import cli, paths, value, vi
from mbb_suite import task as task_lib
from mbb_suite.paths import data_dir

BASE = data_dir("baselines")
VI_CAR = BASE / "vi_car.npz"


@pytest.fixture
def user_data(tmp_path, monkeypatch):
    folder = tmp_path / "user-data"
    monkeypatch.setenv(paths.DATA_ENV, str(folder))
    return folder


def _mlp_artifact(path):
    task = task_lib.load("car")
    model = value.MLPValue(task.obs_dim)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_()
    meta = {"task": task.name, "value_hash": task.value_hash, "model_hash": task.model_hash,
            "task_toml": task.source, "gamma": 0.998, "dt": task.dt, "source": "vi"}
    return value.save_mlp(path, model, meta), model


# --- item 1: default paths -------------------------------------------------------------------------
def test_user_data_dir_is_mbb_data_else_dot_data(tmp_path, monkeypatch):
    monkeypatch.delenv(paths.DATA_ENV, raising=False)
    monkeypatch.chdir(tmp_path)
    assert paths.user_data_dir() == tmp_path / "data"
    assert paths.output_path(None, "vi_car.npz") == tmp_path / "data" / "vi_car.npz"
    monkeypatch.setenv(paths.DATA_ENV, str(tmp_path / "elsewhere"))
    assert paths.output_path(None, "vi_car.npz") == tmp_path / "elsewhere" / "vi_car.npz"


def test_writing_over_a_shipped_artifact_needs_force(tmp_path):
    with pytest.raises(ValueError, match="vi_car.npz.*--force"):
        paths.output_path(VI_CAR, "vi_car.npz")
    with pytest.raises(ValueError, match="--force"):   # the same file reached through ..
        paths.output_path(BASE / "sweeps" / ".." / "vi_car.npz", "x")
    assert paths.output_path(VI_CAR, "vi_car.npz", force=True) == VI_CAR
    assert paths.output_path(BASE / "vi_new_task.npz", "x") == BASE / "vi_new_task.npz"   # a new file: allowed
    assert paths.output_path(tmp_path / "vi_car.npz", "x") == tmp_path / "vi_car.npz"     # elsewhere: allowed


def test_commands_refuse_to_overwrite_shipped_files_before_any_work(capsys):
    before = VI_CAR.read_bytes()
    assert cli.main(["vi", "--task", "car", "--out", str(VI_CAR), "--quiet"]) == 2
    assert cli.main(["fit", "--task", "car", "--out", str(BASE / "vm_vi_car.pt")]) == 2
    assert cli.main(["mpc", "--task", "car", "--n", "1", "--out", str(VI_CAR)]) == 2
    err = capsys.readouterr().err
    assert err.count("--force") == 3 and "vi_car.npz" in err and "vm_vi_car.pt" in err
    assert VI_CAR.read_bytes() == before
    for name in ("vi", "fit", "mpc"):
        parser = cli.build_parser(load={name})
        sub = parser._subparsers._group_actions[0].choices[name]
        text = sub.format_help()
        assert "MBB_DATA" in text and "./data" in text and "--force" in text, name


def test_vi_writes_to_the_user_data_folder_by_default(user_data, capsys):
    assert cli.main(["vi", "--task", "car", "--grid", "6,6,4", "--max-sweeps", "3", "--quiet"]) in (0, 1)
    out = user_data / "vi_car.npz"
    assert out.is_file() and str(out) in capsys.readouterr().out
    assert vi.load(out, "car", None).metadata[vi.CHECKSUM_KEY] == vi.npz_sha256(vi.read_npz(out))


def test_fit_reads_the_user_grid_first_then_the_shipped_one(user_data):
    assert paths.find_input("vi_car.npz") == VI_CAR
    user_data.mkdir()
    shutil.copy(VI_CAR, user_data / "vi_car.npz")
    assert paths.find_input("vi_car.npz") == user_data / "vi_car.npz"
    with pytest.raises(FileNotFoundError, match="mpc_car.npz.*user-data"):
        paths.find_input("mpc_car.npz", shipped=False)
    from mbb_suite.value import fit

    with pytest.raises(FileNotFoundError, match="mpc_car.npz"):
        fit.fit("car", "mpc", epochs=1)


def test_fit_writes_to_the_user_data_folder(user_data, monkeypatch, capsys):
    from mbb_suite.value import fit

    task = task_lib.load("car")
    seen = {}

    def tiny(path, task_, n, seed, gamma=None, progress=True):   # no ray rendering: fast
        seen["vi"] = path
        rng = np.random.default_rng(0)
        return rng.normal(size=(40, task.obs_dim)).astype(np.float32), rng.normal(size=40), {"src": "test"}

    monkeypatch.setattr(fit, "vi_dataset", tiny)
    assert cli.main(["fit", "--task", "car", "--epochs", "1", "--n", "40"]) == 0
    out = user_data / "vm_vi_car.pt"
    assert seen["vi"] == VI_CAR and out.is_file() and f"wrote {out}" in capsys.readouterr().out
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        value.load(out, task="car")


# --- item 2: checksums -----------------------------------------------------------------------------
def test_shipped_artifacts_carry_a_verified_checksum():
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # no "no payload checksum" warning
        for path in sorted(BASE.glob("vm_*.pt")) + sorted(BASE.glob("vi_*.npz")):
            assert value.read_metadata(path)[vi.CHECKSUM_KEY], path


def test_saved_mlp_has_its_checksum_and_loads_silently(tmp_path):
    path, model = _mlp_artifact(tmp_path / "vm.pt")
    meta = value.read_metadata(path)
    assert meta[vi.CHECKSUM_KEY] == value.mlp_sha256(model.state_dict(), model.obs_dim, model.hidden)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        vm = value.load(path, task="car")
    x = torch.randn(5, model.obs_dim)
    assert torch.equal(vm(x), model(x))


def _data_span(path, zip_name_part="/data/"):
    """Byte offset and size of the largest tensor record stored in a torch zip file."""
    with zipfile.ZipFile(path) as z:
        info = max((i for i in z.infolist() if zip_name_part in i.filename), key=lambda i: i.file_size)
    raw = path.read_bytes()
    header = info.header_offset
    name_len = int.from_bytes(raw[header + 26:header + 28], "little")
    extra_len = int.from_bytes(raw[header + 28:header + 30], "little")
    return header + 30 + name_len + extra_len, info.file_size


def test_flipped_bytes_in_tensor_data_are_refused(tmp_path):
    path, _ = _mlp_artifact(tmp_path / "vm.pt")
    start, size = _data_span(path)
    assert size > 1000
    raw = bytearray(path.read_bytes())
    middle = start + size // 2
    for i in range(middle, middle + 64):
        raw[i] ^= 0xFF
    path.write_bytes(bytes(raw))
    for read in (value.load, value.read_metadata):
        with pytest.raises(ValueError, match=rf"{path}.*(checksum mismatch|unreadable)"):
            read(path)


def test_edited_payloads_are_refused(tmp_path):
    path, _ = _mlp_artifact(tmp_path / "vm.pt")
    payload = torch.load(path, weights_only=True)
    key = sorted(payload["state_dict"])[0]
    payload["state_dict"][key] = payload["state_dict"][key] + 1e-6   # a well-formed file, edited
    torch.save(payload, path)
    with pytest.raises(ValueError, match=rf"{path}: payload checksum mismatch: the file is corrupt or was edited"):
        value.load(path)
    npz = tmp_path / "vi_car.npz"
    arrays = vi.read_npz(VI_CAR)
    arrays["values"] = arrays["values"].copy()
    arrays["values"].flat[7] += 1.0
    np.savez(npz, **arrays)
    for read in (lambda p: vi.load(p, "car", 0.998), value.load, value.read_metadata):
        with pytest.raises(ValueError, match=rf"{npz}: payload checksum mismatch"):
            read(npz)


@pytest.mark.parametrize("keep", [0.5, 0.05])
def test_truncated_artifacts_name_the_path(tmp_path, keep):
    pt, _ = _mlp_artifact(tmp_path / "vm.pt")
    npz = tmp_path / "vi_car.npz"
    shutil.copy(VI_CAR, npz)
    for path in (pt, npz):
        raw = path.read_bytes()
        path.write_bytes(raw[: int(len(raw) * keep)])
    for read in (value.load, value.read_metadata):
        for path in (pt, npz):
            with pytest.raises(ValueError, match=rf"{path}: unreadable"):
                read(path)
    with pytest.raises(ValueError, match=rf"{npz}: unreadable"):
        vi.load(npz, "car", 0.998)


def test_artifacts_without_a_checksum_load_with_a_warning(tmp_path):
    """The documented policy: a file written before checksums existed loads, unverified, with a
    UserWarning asking to re-save it (a file *with* a checksum that does not match is refused)."""
    path, _ = _mlp_artifact(tmp_path / "vm.pt")
    payload = torch.load(path, weights_only=True)
    del payload["metadata"][vi.CHECKSUM_KEY]
    torch.save(payload, path)
    with pytest.warns(UserWarning, match=rf"{path}: artifact has no payload checksum.*re-save"):
        value.load(path, task="car")
    npz = tmp_path / "vi_car.npz"
    arrays = vi.read_npz(VI_CAR)
    meta = json.loads(str(arrays["metadata"]))
    del meta[vi.CHECKSUM_KEY]
    arrays["metadata"] = np.array(json.dumps(meta, sort_keys=True))
    np.savez(npz, **arrays)
    with pytest.warns(UserWarning, match="re-save"):
        vi.load(npz, "car", 0.998)


def test_vi_save_and_mpc_save_dataset_add_the_checksum(tmp_path):
    from mbb_suite.mpc.data import save_dataset

    result = vi.load(VI_CAR, "car", 0.998)
    out = vi.save(result, tmp_path / "again.npz")
    arrays, meta = vi.read_npz_artifact(out)
    assert meta[vi.CHECKSUM_KEY] == vi.npz_sha256(arrays)
    np.testing.assert_array_equal(vi.load(out, "car", 0.998).values, result.values)
    data = save_dataset(tmp_path / "mpc.npz", {"labels": np.arange(4.0), "observations": np.ones((4, 11), np.float32)},
                        {"task": "car", "gamma": 0.998})
    arrays, meta = vi.read_npz_artifact(data)
    assert meta[vi.CHECKSUM_KEY] == vi.npz_sha256(arrays) and meta["task"] == "car"
