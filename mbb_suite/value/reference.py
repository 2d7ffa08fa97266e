"""The reference code's car V^M as suite artifacts (``mbb-suite import-reference``).

The paper's runs (its authors' code, ``SFU-MARS/SL_optCtrl``) loaded a car V^M solved by *their* value
iteration: a 25 × 25 × 9 grid over ``[x, y, theta]`` discounted 0.93 per 0.6 s backup, and a 64-64
tanh network trained on 50,000 samples of it. The recovered files are shipped in
``baselines/reference/`` (see its README for provenance); this module converts them into the two
forms :func:`mbb_suite.value.load` reads:

* ``vi_car_reference.npz``: the grid as a :class:`~mbb_suite.vi.VIResult` artifact (θ not periodic,
  as in the reference; node events from this suite's sets at the reference's 0.2 m margin, which
  agree with the grid's terminal values on every node);
* ``vm_vi_car_reference.pt``: the network as an :class:`~mbb_suite.value.MLPValue` (torch's
  ``Linear.weight`` is the reference's ``W`` transposed), its ``obs_mean`` / ``obs_std`` the per-column
  mean and sample std (ddof 1) of the 50,000 training states' 11-D observations with the rays rendered
  in this suite's car scene. A few training states (near the walls) are in contact in this scene;
  they are rendered without the contact check, so the statistics cover all 50,000 rows as the
  reference's training file did.

The MPC-data network (``car_vm_mpc_weights.npz``) is shipped but not converted: its input was
standardised by the statistics of a cleaned training file (``valFunc_mpc_filled_cleaned.csv``) that
was not recovered, and which rows it kept is unknown (see :data:`MPC_SKIPPED`).

Both artifacts break D6: they discount ``0.93`` per 0.6 s backup, not ``gamma`` per env step. Their
metadata says so (``discount_override: true``, ``discount_per_backup``, ``vi_dt``, ``note``) next to
``gamma`` = 0.998, the RL discount they are meant to be used with, and ``value.load`` refuses them when
given a ``gamma`` unless called with ``discount_override=True``.
"""

from __future__ import annotations

import argparse
import hashlib
import time
from pathlib import Path

import numpy as np

from mbb_suite import task as task_lib

__all__ = ["SOURCES", "REFERENCE_VI", "DISCOUNT_PER_BACKUP", "VI_DT", "GAMMA", "NOTE", "MPC_SKIPPED", "OUTPUTS",
           "reference_dir", "verify_sources", "load_weights", "numpy_forward", "grid_result", "mlp_model",
           "read_samples", "render_all", "start_states", "import_reference", "add_import_reference_parser"]

REPOSITORY = "SFU-MARS/SL_optCtrl"
DISCOUNT_PER_BACKUP = 0.93       # the reference VI's discount per backup
VI_DT = 0.6                      # s per reference VI backup (one Euler step)
GAMMA = 0.998                    # the RL discount (PPO) the reference V^M was used with
OUTPUTS = {"grid": "vi_car_reference.npz", "vi_mlp": "vm_vi_car_reference.pt"}

# The files in baselines/reference/: where they came from and their sha256 (verified before use).
SOURCES = {
    "grid": {"file": "car_vi_boltzmann_angle.npy", "path": "value_iteration/value_boltzmann_angle.npy",
             "blob": "cb3a853",
             "sha256": "06226ecffba91a2f44e5e6a41a813458c8b9635c05c8a190c7be70588dca552d",
             "what": "the car VI value grid (25, 25, 9) over x, y in [-5, 5], theta in [-pi, pi] (not periodic)"},
    "samples": {"file": "car_vi_samples.npz", "path": "env_difficult_valFunc.csv", "blob": "342f157",
                "sha256": "c4261af183bf10195d1ea4fb403ba47d88c47f3e73a2193c62a2daf45006447a",
                "what": "the 50,000 states (x, y, theta) and labels (value) the car V^M network was trained on"},
    "vi_weights": {"file": "car_vm_vi_weights.npz", "path": "tf_model/dubinsCar/vf_weights.pkl", "blob": "ab7e537",
                   "sha256": "81a3fbe0fd94e3bb74fc1ca5b5561cf8e3354b7cb1feef61c74ad8938ccbfb12",
                   "what": "the car V^M network trained on those samples: 11 -> 64 tanh -> 64 tanh -> 1, y = x W + b"},
    "mpc_weights": {"file": "car_vm_mpc_weights.npz", "path": "tf_model/dubinsCar/vf_mpc_weights.pkl",
                    "blob": "c2d6b9a",
                    "sha256": "7ad59296e7f0743acc136af4d71cff9b12989c4543fd80010cee4a13d1c828d2",
                    "what": "the MPC-data car V^M network, same layout (not converted: MPC_SKIPPED)"},
}

# The reference VI (value_iteration_car_3d.py) in this suite's [vi] terms.
REFERENCE_VI = {
    "grid": {"low": [-5.0, -5.0, -np.pi], "high": [5.0, 5.0, np.pi], "size": [25, 25, 9],
             "periodic": [False, False, False]},
    "action_size": [9, 9], "action_low": [-2.0, -1.0], "action_high": [2.0, 1.0],
    "dt": VI_DT, "substeps": 1, "integrator": "euler", "margin": 0.2, "mode": "boltzmann", "temperature": 1.0,
    "tolerance": 0.5, "discount_per_backup": DISCOUNT_PER_BACKUP,
}

NOTE = ("Imported from the reference code (SFU-MARS/SL_optCtrl), not solved by this suite: D6 is overridden. "
        "The reference VI discounts 0.93 per 0.6 s backup (this suite: gamma ** (vi.dt / dt) = 0.998 ** 12 = 0.976); "
        "gamma = 0.998 is the RL discount it is meant to be used with. It differs from tasks/car.toml [vi] in: "
        "omega in [-1, 1] rad/s (v in [-2, 2] m/s, 9 x 9 actions); one Euler step of 0.6 s per backup (car.toml: 6 "
        "sub-steps with events after each); crash margin 0.2 m around the cubes (car.toml: 0.3 m); walls at +-4.8 m "
        "(the +-5 m grid edge less the margin; car.toml: 4.9 m less 0.3 m); goal theta in [90, 135] deg within 1 m of "
        "(3.5, 3.5) (car.toml: 110 +- 43 deg); theta not periodic (the reference wraps theta' into [-pi, pi] "
        "and interpolates without wrap-around); a goal successor takes the interpolated grid value, a crash "
        "successor 0.93 * -400; Boltzmann backup p ~ exp(Q / 100), Gauss-Seidel sweeps until max |dV| < 0.5.")

MPC_SKIPPED = ("car_vm_mpc_weights.npz is not converted: the reference standardised its input by the statistics of "
               "its cleaned MPC training file (data/dubinsCar/env_difficult/valFunc_mpc_filled_cleaned.csv), which was "
               "not recovered. The raw trajectories (env_difficult_valFunc_mpc.csv, 400 plans x 80 steps) do not fix "
               "them: which rows the cleaning kept is unknown, and the plausible choices (all rows, solved plans "
               "only, ...) move the network's V^M at the start between about +18 and +27.")


def reference_dir() -> Path:
    """The shipped ``baselines/reference`` folder."""
    from mbb_suite.paths import data_dir

    return data_dir("baselines") / "reference"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def verify_sources(folder: "str | Path | None" = None, keys=tuple(SOURCES)) -> dict[str, Path]:
    """Paths of the reference files in ``folder`` (default :func:`reference_dir`) after checking each
    against its recorded sha256 (``ValueError`` naming the file on a mismatch, ``FileNotFoundError``
    when one is missing)."""
    folder = reference_dir() if folder is None else Path(folder)
    out = {}
    for key in keys:
        path = folder / SOURCES[key]["file"]
        if not path.is_file():
            raise FileNotFoundError(f"{path}: reference file not found (shipped in baselines/reference/)")
        actual = _sha256(path)
        if actual != SOURCES[key]["sha256"]:
            raise ValueError(f"{path}: checksum mismatch: the file is corrupt or was edited (expected sha256 "
                             f"{SOURCES[key]['sha256'][:12]}..., file has {actual[:12]}...)")
        out[key] = path
    return out


def _provenance(key: str) -> dict:
    src = SOURCES[key]
    return {"repo": REPOSITORY, "path": src["path"], "blob": src["blob"], "file": f"baselines/reference/{src['file']}",
            "sha256": src["sha256"]}


def load_weights(path: "str | Path") -> dict[str, np.ndarray]:
    """``W1, b1, W2, b2, W3, b3`` of a reference network (``y = x W + b``)."""
    with np.load(path, allow_pickle=False) as data:
        weights = {k: np.asarray(data[k]) for k in ("W1", "b1", "W2", "b2", "W3", "b3")}
    shapes = {k: v.shape for k, v in weights.items()}
    if shapes != {"W1": (11, 64), "b1": (64,), "W2": (64, 64), "b2": (64,), "W3": (64, 1), "b3": (1,)}:
        raise ValueError(f"{path}: field 'W1': expected an 11-64-64-1 network, got shapes {shapes}")
    return weights


def numpy_forward(weights: dict, obs: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """The reference network in numpy: ``clip((obs - mean) / std, -5, 5)``, two tanh layers, linear out."""
    x = np.clip((np.asarray(obs, dtype=np.float64) - mean) / std, -5.0, 5.0)
    h = np.tanh(x @ weights["W1"] + weights["b1"])
    h = np.tanh(h @ weights["W2"] + weights["b2"])
    return (h @ weights["W3"] + weights["b3"])[:, 0]


def read_samples(path: "str | Path") -> tuple[np.ndarray, np.ndarray]:
    """The training states ``(N, 3)`` ``[x, y, theta]`` and their labels ``(N,)``."""
    with np.load(path, allow_pickle=False) as data:
        states = np.column_stack([data["x"], data["y"], data["theta"]]).astype(np.float64)
        return states, np.asarray(data["value"], dtype=np.float64)


def _check_task(task: task_lib.Task) -> None:
    if task.robot.name != "car" or task.obs_dim != 11:
        raise ValueError(f"{task.label}: the reference V^M is for the car (11-D observation [x, y, theta, d1..d8]); "
                         f"this task drives a {task.robot.name} with {task.obs_dim}-D observations")


def render_all(task, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Observations ``(N, 11)`` of every state, the rays cast in the task's MuJoCo scene with the car
    teleported there, and a mask of the states the scene finds in contact: those are placed without
    the contact check (unlike :func:`mbb_suite.value.render_observations`, which drops them)."""
    import mujoco

    from mbb_suite import envs

    env = envs.make(task_lib.load(task))
    base = env.unwrapped
    obs = np.empty((len(states), base.task.obs_dim), dtype=np.float32)
    contact = np.zeros(len(states), dtype=bool)
    for i, s in enumerate(np.asarray(states, dtype=np.float64)):
        try:
            obs[i], _ = env.reset(options={"state": s})
        except ValueError:
            s = base._check_state(s)            # still refuses a state outside the arena
            mujoco.mj_resetData(base.model, base.data)
            base._write_state(s)
            mujoco.mj_forward(base.model, base.data)
            obs[i] = base._observation(s)
            contact[i] = True
    env.close()
    return obs, contact


def start_states(task, n: int, seed: int) -> np.ndarray:
    """``n`` states uniform over the task's start box (seeded)."""
    task = task_lib.load(task)
    return np.random.default_rng(seed).uniform(task.start_low, task.start_high, size=(n, task.state_dim))


def _task_metadata(task: task_lib.Task) -> dict:
    return {"task": task.name, "model_hash": task.model_hash, "value_hash": task.value_hash,
            "task_path": str(task.path), "task_toml": task.source, "gamma": GAMMA, "dt": float(task.dt),
            "vi_dt": VI_DT, "discount_per_backup": DISCOUNT_PER_BACKUP, "discount_override": True,
            "source": "reference", "note": NOTE}


def grid_result(task, folder: "str | Path | None" = None):
    """The reference grid as a :class:`~mbb_suite.vi.VIResult` for ``task`` (metadata without the
    numbers :func:`import_reference` adds)."""
    import mbb_suite
    from mbb_suite import vi

    task = task_lib.load(task)
    _check_task(task)
    files = verify_sources(folder, ("grid",))
    values = np.load(files["grid"], allow_pickle=False).astype(np.float64)
    g = REFERENCE_VI["grid"]
    grid = vi.Grid(tuple(g["low"]), tuple(g["high"]), tuple(g["size"]), tuple(g["periodic"]))
    if values.shape != grid.size:
        raise ValueError(f"{files['grid']}: field 'values': shape {values.shape}, expected {grid.size}")
    reduced = task.reduced()
    events = vi.classify(reduced, grid.points(), REFERENCE_VI["margin"]).reshape(grid.size)
    event_values = vi._event_values(reduced)
    terminal_by_value = np.isin(values, event_values[[vi.GOAL, vi.COLLISION]])   # the car's only events
    agree = bool(np.array_equal(events != vi.NONE, terminal_by_value)
                 and np.all(values[events != vi.NONE] == event_values[events[events != vi.NONE]]))
    settings = vi.VISettings(
        grid=grid, action_size=tuple(REFERENCE_VI["action_size"]), action_low=tuple(REFERENCE_VI["action_low"]),
        action_high=tuple(REFERENCE_VI["action_high"]), dt=VI_DT, substeps=REFERENCE_VI["substeps"],
        integrator=REFERENCE_VI["integrator"], margin=REFERENCE_VI["margin"], mode=REFERENCE_VI["mode"],
        temperature=REFERENCE_VI["temperature"], tolerance=REFERENCE_VI["tolerance"], max_sweeps=500,
        block_size=16384, policy_action_size=tuple(REFERENCE_VI["action_size"]), policy_dt=VI_DT,
        policy_substeps=REFERENCE_VI["substeps"], discount_per_backup=DISCOUNT_PER_BACKUP)
    metadata = {
        "format_version": vi.FORMAT_VERSION, **_task_metadata(task), "provenance": _provenance("grid"),
        "mode": settings.mode, "state_names": list(task.robot.state_names), "grid": grid.to_dict(),
        "settings": settings.to_dict(), "reference_vi": REFERENCE_VI, "version": mbb_suite.__version__,
        "event_names": list(vi.EVENTS), "event_values": event_values.tolist(), "events_match_values": agree,
        "sweeps": None, "converged": None, "residual": None,    # not solved here
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    return vi.VIResult(grid, values, events.astype(np.int8), np.zeros((0, 3)), metadata)


def mlp_model(weights: dict, mean: np.ndarray, std: np.ndarray):
    """An :class:`~mbb_suite.value.MLPValue` holding the reference network and its standardisation."""
    import torch

    from mbb_suite.value.mlp import MLPValue

    model = MLPValue(11, (64, 64))
    with torch.no_grad():
        for layer, (w, b) in zip((model.net[0], model.net[2], model.net[4]),
                                 (("W1", "b1"), ("W2", "b2"), ("W3", "b3"))):
            layer.weight.copy_(torch.from_numpy(np.ascontiguousarray(weights[w].T, dtype=np.float32)))
            layer.bias.copy_(torch.from_numpy(np.asarray(weights[b], dtype=np.float32)))
        model.obs_mean.copy_(torch.from_numpy(np.asarray(mean, dtype=np.float32)))
        model.obs_std.copy_(torch.from_numpy(np.asarray(std, dtype=np.float32)))
    return model


def _r2(pred: np.ndarray, labels: np.ndarray) -> float:
    return float(1.0 - np.mean((pred - labels) ** 2) / np.var(labels))


def import_reference(task="car", out_dir: "str | Path | None" = None, *, folder: "str | Path | None" = None,
                     force: bool = False, n_start: int = 1000, seed: int = 0) -> dict:
    """Write ``vi_car_reference.npz`` and ``vm_vi_car_reference.pt`` into ``out_dir`` (default
    ``<data>/reference``, ``<data>`` being ``$MBB_DATA`` or ``./data``: a subfolder, so the search for a
    task's default V^M among ``<data>/vm_vi_*.pt`` never picks them; replacing a shipped file in
    ``baselines/`` needs ``force``). Returns a summary: the paths, R² of the network on its 50,000 training labels, the
    largest difference between the grid's interpolation and those labels, and V^M at the start region
    (mean over ``n_start`` uniform start states, ``seed``; and at the box centre) for both forms."""
    from mbb_suite import paths, vi
    from mbb_suite.value import render_observations, save_mlp

    task = task_lib.load(task)
    _check_task(task)
    out_dir = paths.user_data_dir() / "reference" if out_dir is None else Path(out_dir).expanduser()
    targets = {key: paths.output_path(out_dir / name, name, force) for key, name in OUTPUTS.items()}   # refused first
    files = verify_sources(folder)
    started = time.perf_counter()

    states, labels = read_samples(files["samples"])
    starts = start_states(task, n_start, seed)
    centre = 0.5 * (task.start_low + task.start_high)
    start_obs, kept = render_observations(task, np.vstack([centre, starts]), progress=False)
    if len(kept) != n_start + 1:
        raise ValueError(f"{task.label}: {n_start + 1 - len(kept)} start states are in contact in the scene")

    # The grid.
    result = grid_result(task, folder)
    grid_labels = result.value(states)
    grid_start = result.value(start_obs)
    label_diff = float(np.abs(grid_labels - labels).max())
    result.metadata.update(
        labels_max_abs_diff=label_diff, n_labels=int(len(labels)),
        vm_start={"mean": float(grid_start[1:].mean()), "centre": float(grid_start[0]), "n": n_start, "seed": seed},
        samples_provenance=_provenance("samples"))
    grid_path = vi.save(result, targets["grid"])

    # The network: standardised by the training states' observations, rays rendered in this scene.
    weights = load_weights(files["vi_weights"])
    obs, contact = render_all(task, states)
    mean, std = obs.astype(np.float64).mean(axis=0), obs.astype(np.float64).std(axis=0, ddof=1)
    model = mlp_model(weights, mean, std)
    pred = model.predict(obs)
    net_start = model.predict(start_obs)
    fit = {"r2": _r2(pred, labels), "mse": float(np.mean((pred - labels) ** 2)),
           "r2_contact_free": _r2(pred[~contact], labels[~contact]), "n": int(len(labels)),
           "n_contact": int(contact.sum()), "labels": "the 50,000 training labels (linear interpolation of the grid)"}
    metadata = {
        **_task_metadata(task), "provenance": {"weights": _provenance("vi_weights"), "samples": _provenance("samples")},
        "standardisation": {"rows": int(len(states)), "ddof": 1, "clip": 5.0,
                            "rays": "rendered in this suite's car scene at each training state; "
                                    f"{int(contact.sum())} states in contact there (within the car's radius of "
                                    "the walls) placed without the contact check",
                            "mean": mean.tolist(), "std": std.tolist()},
        "fit": fit, "n_samples": int(len(labels)),
        "vm_start": {"mean": float(net_start[1:].mean()), "centre": float(net_start[0]), "n": n_start, "seed": seed},
        "mpc_network": MPC_SKIPPED, "version": __import__("mbb_suite").__version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    mlp_path = save_mlp(targets["vi_mlp"], model, metadata)
    return {"grid": grid_path, "vi_mlp": mlp_path, "mpc_mlp": None, "mpc_skipped": MPC_SKIPPED,
            "grid_labels_max_abs_diff": label_diff, "grid_vm_start": result.metadata["vm_start"],
            "mlp_fit": fit, "mlp_vm_start": metadata["vm_start"], "seconds": time.perf_counter() - started}


def add_import_reference_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``mbb-suite import-reference [--task car] [--out-dir DIR] [--force]``."""
    p = subparsers.add_parser(
        "import-reference", help="convert the reference code's car V^M (baselines/reference/) into suite artifacts",
        description="Convert the reference code's car V^M (SFU-MARS/SL_optCtrl; files in baselines/reference/) "
                    "into vi_car_reference.npz (grid) and vm_vi_car_reference.pt (network). They discount 0.93 "
                    "per 0.6 s backup, not gamma per step (D6 overridden): value.load refuses them with a gamma "
                    "unless discount_override=True. Writes into <data>/reference (<data> = $MBB_DATA, else ./data) "
                    "by default; the shipped ones are rebuilt with --out-dir baselines --force.")
    p.add_argument("--task", default="car", help="a car task whose scene renders the rays (default car)")
    p.add_argument("--out-dir", type=Path, default=None,
                   help="output folder (default <data>/reference, <data> = $MBB_DATA or ./data)")
    p.add_argument("--force", action="store_true", help="allow replacing the shipped artifacts in baselines/")
    p.add_argument("--n-start", type=int, default=1000, help="start states V^M at the start is averaged over")
    p.add_argument("--seed", type=int, default=0, help="seed of the start states")
    p.set_defaults(func=_run_import)
    return p


def _run_import(args) -> int:
    from mbb_suite.io.checks import check_int

    check_int("--n-start", args.n_start, 1)
    check_int("--seed", args.seed, 0, 2**32 - 1)
    import torch

    torch.set_num_threads(1)
    s = import_reference(args.task, args.out_dir, force=args.force, n_start=args.n_start, seed=args.seed)
    print(f"grid    {s['grid']}: max |interpolation - labels| {s['grid_labels_max_abs_diff']:.2e} on 50,000 "
          f"samples; V^M at the start {s['grid_vm_start']['mean']:+.1f} (centre {s['grid_vm_start']['centre']:+.1f})")
    print(f"network {s['vi_mlp']}: R^2 {s['mlp_fit']['r2']:.3f} on its 50,000 training labels "
          f"({s['mlp_fit']['r2_contact_free']:.3f} without the {s['mlp_fit']['n_contact']} states in contact here); "
          f"V^M at the start {s['mlp_vm_start']['mean']:+.1f} (centre {s['mlp_vm_start']['centre']:+.1f})")
    print(f"MPC network: {s['mpc_skipped']}")
    print("both discount 0.93 per 0.6 s backup (D6 overridden): load with "
          "value.load(path, task=..., gamma=0.998, discount_override=True)")
    return 0
