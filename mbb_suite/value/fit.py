"""``mbb-suite fit``: build the MLP V^M (D7 b) from VI samples or a labelled MPC dataset.

VI source: ``n`` states drawn uniformly from the VI grid box, rejecting those whose robot overlaps an
obstacle or a wall; each is labelled with the VI value (grid interpolation) and its 8 rays are cast
in the MuJoCo scene with the robot teleported there (docs/methods.md, "V^M"). MPC source: the ``.npz`` that
``mbb-suite mpc`` writes (observations with rendered rays and discounted-return labels).

Default paths (``<data>`` is ``$MBB_DATA`` if set, else ``./data``, :func:`mbb_suite.paths.user_data_dir`):
the VI grid is ``<data>/vi_<task>.npz`` if it exists, else the shipped ``baselines/vi_<task>.npz``;
the MPC dataset is ``<data>/mpc_<task>.npz``; the network is written to
``<data>/vm_<source>_<task>.pt``. A shipped artifact in ``baselines/`` is only written with an
explicit ``--out`` there, and only replaced with ``--force`` too.

A VI grid solved with ``[vi] discount_per_backup`` (D6 overridden) is only fit with
``--discount-override``; the network then records ``discount_override``, ``discount_per_backup`` and
``vi_dt`` of its grid, so loading it with a ``gamma`` needs ``discount_override=True`` too.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

import mbb_suite
from mbb_suite import task as task_lib
from mbb_suite import paths
from mbb_suite.value import fit_mlp, render_observations, sample_free_states, save_mlp


def vi_dataset(vi_path: "str | Path", task, n: int, seed: int, gamma: float | None = None,
               progress: bool = True, discount_override: bool = False) -> tuple[np.ndarray, np.ndarray, dict]:
    """Observations (rays rendered in MuJoCo) and VI labels of ``n`` free states."""
    from mbb_suite import vi

    task = task_lib.load(task)
    result = vi.load(vi_path, task, gamma, discount_override=discount_override)
    grid = result.grid
    states = sample_free_states(task, np.array(grid.low), np.array(grid.high), n, seed)
    obs, kept = render_observations(task, states, progress)
    labels = result.value(states[kept])
    return obs, labels, dict(result.metadata)


def mpc_dataset(path: "str | Path", task, gamma: float | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """Observations and labels of a labelled MPC dataset (``mbb-suite mpc``)."""
    import json

    from mbb_suite.value import check_metadata

    with np.load(path, allow_pickle=False) as data:
        for key in ("observations", "labels", "metadata"):
            if key not in data.files:
                raise ValueError(f"{path}: field '{key}': missing from the MPC dataset")
        metadata = json.loads(str(data["metadata"]))
        check_metadata(metadata, str(path), task, gamma)
        return data["observations"], data["labels"], metadata


def fit(task, source: str, out: "str | Path | None" = None, *, vi_path=None, data_path=None, n: int = 50_000,
        epochs: int = 300, seed: int = 0, gamma: float = 0.998, progress: bool = True,
        force: bool = False, discount_override: bool = False) -> tuple[Path, dict]:
    """Fit the MLP V^M and save it (default paths in the module docstring); returns ``(path, metrics)``."""
    task = task_lib.load(task)
    start = time.time()
    if source not in ("vi", "mpc"):
        raise ValueError(f"unknown V^M source {source!r}, expected 'vi' or 'mpc'")
    out = paths.output_path(out, f"vm_{source}_{task.name}.pt", force)   # refused before any work
    if source == "vi":
        vi_path = Path(vi_path) if vi_path else paths.find_input(f"vi_{task.name}.npz")
        extra = {"discount_override": True} if discount_override else {}
        obs, labels, origin = vi_dataset(vi_path, task, n, seed, gamma, progress, **extra)
        origin_path = vi_path
    elif source == "mpc":
        data_path = Path(data_path) if data_path else paths.find_input(f"mpc_{task.name}.npz", shipped=False)
        obs, labels, origin = mpc_dataset(data_path, task, gamma)
        origin_path = data_path
    else:
        raise ValueError(f"unknown V^M source {source!r}, expected 'vi' or 'mpc'")
    model, metrics = fit_mlp(obs, labels, epochs=epochs, seed=seed, progress=progress)
    metadata = {"task": task.name, "value_hash": task.value_hash, "model_hash": task.model_hash,
                "task_toml": task.source, "gamma": gamma, "dt": task.dt, "source": source,
                "origin": str(origin_path), "origin_metadata": origin, "n_samples": int(len(labels)),
                "fit": metrics, "seconds": round(time.time() - start, 1), "version": mbb_suite.__version__}
    if origin.get("discount_override"):      # the labels' discount is the grid's, not gamma per step
        metadata.update(discount_override=True, discount_per_backup=origin.get("discount_per_backup"),
                        vi_dt=origin.get("vi_dt"))
    save_mlp(out, model, metadata)
    return out, metrics


def add_fit_parser(subparsers) -> None:
    p = subparsers.add_parser("fit", help="train the MLP V^M on VI samples or a labelled MPC dataset",
                              description="Train the MLP V^M. <data> is $MBB_DATA if set, else ./data: the "
                                          "network goes to <data>/vm_<source>_<task>.pt by default; the "
                                          "shipped baselines/ are only written with an explicit --out there, "
                                          "and an existing file there is only replaced with --force.")
    p.add_argument("--task", required=True)
    p.add_argument("--source", choices=["vi", "mpc"], default="vi")
    p.add_argument("--vi", help="VI artifact (default <data>/vi_<task>.npz, else the shipped baselines/vi_<task>.npz)")
    p.add_argument("--data", help="MPC dataset (default <data>/mpc_<task>.npz)")
    p.add_argument("--n", type=int, default=50_000, help="VI samples (paper: 50,000 for the car)")
    p.add_argument("--epochs", type=int, default=300)
    p.add_argument("--gamma", type=float, default=0.998)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--discount-override", action="store_true",
                   help="accept a VI grid whose discount overrides D6 ([vi] discount_per_backup); the network "
                        "records the override")
    p.add_argument("--out", help="output .pt (default <data>/vm_<source>_<task>.pt, <data> = $MBB_DATA or ./data)")
    p.add_argument("--force", action="store_true", help="allow --out to replace an existing shipped artifact in baselines/")
    p.set_defaults(func=_run_fit)


def _run_fit(args) -> int:
    from mbb_suite.io.checks import check_int, check_number

    check_int("--n", args.n, 2)   # one sample at least is held out
    check_int("--epochs", args.epochs, 1)
    check_number("--gamma", args.gamma, 0.0, 1.0, low_open=True)
    check_int("--seed", args.seed, 0, 2**32 - 1)
    import torch

    torch.set_num_threads(1)   # a 64-64 MLP gains nothing from threads; two oversubscribe 2 cores
    out, m = fit(args.task, args.source, args.out, vi_path=args.vi, data_path=args.data, n=args.n,
                 epochs=args.epochs, seed=args.seed, gamma=args.gamma, force=getattr(args, "force", False),
                 discount_override=getattr(args, "discount_override", False))
    print(f"V^M fit on {m['n_train']} samples: train MSE {m['train_mse']:.1f} R^2 {m['train_r2']:.3f} | "
          f"held-out ({m['n_test']}) MSE {m['test_mse']:.1f} R^2 {m['test_r2']:.3f}")
    print(f"wrote {out}")
    return 0
