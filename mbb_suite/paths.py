"""Where the suite's data files live: beside the package in a checkout or editable install,
under ``<prefix>/share/mbb-suite`` after a regular ``pip install``."""

from __future__ import annotations

import sys
from pathlib import Path

_CHECKOUT = Path(__file__).resolve().parent.parent
_SHARE = Path(sys.prefix) / "share" / "mbb-suite"


def data_dir(name: str) -> Path:
    """Return the folder ``assets``, ``tasks`` or ``baselines`` of this installation."""
    for root in (_CHECKOUT, _SHARE):
        if (root / name).is_dir():
            return root / name
    raise FileNotFoundError(f"mbb-suite data folder {name!r} found neither in {_CHECKOUT} nor in {_SHARE}")


ASSETS = data_dir("assets")
TASKS = data_dir("tasks")
