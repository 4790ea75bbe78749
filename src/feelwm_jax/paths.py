"""Where the project's data folder is: ``envs/`` (robots, worlds, routes, the trained CPU encoder)."""

from __future__ import annotations

import os
from pathlib import Path


def envs_dir() -> Path:
    """The ``envs/`` data folder: $FEELWM_ENVS, else the repository's."""
    return Path(os.environ.get("FEELWM_ENVS", Path(__file__).resolve().parents[2] / "envs"))
