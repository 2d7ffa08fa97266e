"""Where the suite's files live.

* Shipped data (:func:`data_dir`): ``assets``, ``tasks`` and ``baselines`` beside the package in a
  checkout or editable install, under ``<prefix>/share/mbb-suite`` after a regular ``pip install``.
  ``baselines/`` holds the shipped artifacts (VI grids, V^M networks, training configs).
* User data (:func:`user_data_dir`): where ``mbb-suite vi``, ``fit`` and ``mpc`` write by default --
  ``$MBB_DATA`` if set, else ``./data`` relative to the working directory. The commands never
  overwrite a shipped file by default: writing into ``baselines/`` needs an explicit ``--out`` there,
  and replacing an existing file in ``baselines/`` needs ``--force`` too (:func:`output_path`).
* Reading defaults (:func:`find_input`): the user data folder first, then ``baselines/``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

_CHECKOUT = Path(__file__).resolve().parent.parent
_SHARE = Path(sys.prefix) / "share" / "mbb-suite"
DATA_ENV = "MBB_DATA"


def data_dir(name: str) -> Path:
    """Return the folder ``assets``, ``tasks`` or ``baselines`` of this installation."""
    for root in (_CHECKOUT, _SHARE):
        if (root / name).is_dir():
            return root / name
    raise FileNotFoundError(f"mbb-suite data folder {name!r} found neither in {_CHECKOUT} nor in {_SHARE}")


ASSETS = data_dir("assets")
TASKS = data_dir("tasks")


def user_data_dir() -> Path:
    """The user data folder: ``$MBB_DATA`` if set (and not empty), else ``./data`` (relative to the
    current working directory, resolved at call time). Not created here."""
    env = os.environ.get(DATA_ENV, "").strip()
    return Path(env).expanduser() if env else Path.cwd() / "data"


def baselines_dir() -> Path | None:
    """The shipped ``baselines`` folder, or None if this installation has none."""
    try:
        return data_dir("baselines")
    except FileNotFoundError:
        return None


def in_baselines(path: "str | Path") -> bool:
    """Is ``path`` inside the shipped ``baselines`` folder (after resolving links and ``..``)?"""
    shipped = baselines_dir()
    if shipped is None:
        return False
    return Path(path).expanduser().resolve().is_relative_to(shipped.resolve())


def output_path(out: "str | Path | None", default_name: str, force: bool = False) -> Path:
    """Where a command writes: ``out``, else ``user_data_dir() / default_name``.

    A target inside the shipped ``baselines/`` folder that already exists is refused unless
    ``force`` (``UserError`` naming the file), so a shipped artifact is only replaced on purpose.
    """
    from mbb_suite.io.checks import UserError

    path = Path(out).expanduser() if out is not None else user_data_dir() / default_name
    if in_baselines(path) and path.exists() and not force:
        raise UserError(f"{path} is a shipped artifact in baselines/; pass --force to overwrite it "
                        f"(or write elsewhere: the default is ${DATA_ENV} or ./data)")
    return path


def find_input(name: str, shipped: bool = True) -> Path:
    """The default input file ``name``: ``user_data_dir() / name`` if it exists, else (``shipped``)
    ``baselines/name`` if that exists; ``FileNotFoundError`` listing the places looked at otherwise."""
    candidates = [user_data_dir() / name]
    folder = baselines_dir()
    if shipped and folder is not None:
        candidates.append(folder / name)
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError(f"{name} not found (looked in {', '.join(str(p.parent) for p in candidates)}; "
                            f"the user data folder is ${DATA_ENV} or ./data)")
