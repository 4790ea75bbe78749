"""Reading the JSON specs under ``envs/`` (world maps, routes): one place, so that terrain and routes, which
each read specs, need not import each other for it."""

from __future__ import annotations

import json
from pathlib import Path

from feelwm_jax.paths import envs_dir


class SpecError(ValueError):
    """A world or route spec with a missing or malformed field; the message names file and field."""


def list_specs(kind: str) -> list[str]:
    """Names of the specs in ``envs/<kind>/`` (kind: "worlds" or "routes")."""
    return sorted(p.stem for p in (envs_dir() / kind).glob("*.json"))


def read_spec(kind: str, name_or_path: str, what: str) -> tuple[dict, Path]:
    """The JSON of a spec given by name (``envs/<kind>/NAME.json``) or path; a clear error for an unknown
    name (listing the valid ones) or a file that is not JSON."""
    path = Path(name_or_path)
    if not path.suffix:
        path = envs_dir() / kind / f"{name_or_path}.json"
        if not path.exists():
            raise SpecError(f"unknown {what} {name_or_path!r}; valid: {', '.join(list_specs(kind))}")
    try:
        return json.loads(path.read_text()), path
    except json.JSONDecodeError as e:
        raise SpecError(f"{path}: not valid JSON ({e})") from e
