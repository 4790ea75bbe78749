"""``feelwm collect``: the exploratory policy in B MJX worlds, one MCAP file per finished episode, resumable.

Each world's log stream is split at the steps where ``done`` is set: an episode is every control step
from a reset up to and including the terminal one (the env resets a world at the start of the step after
``done``). The episode still running in a world when collection stops is discarded, never written.

Naming and resume: episodes are ``episode_NNNNN.mcap`` (``EPISODE_GLOB``), numbered in the order they end
(chunk step, then world index). A rerun into the same folder counts the complete files (a crash leaves only
``.episode_*.tmp`` files, which are deleted), checks they were collected with the same robot, start route
and episode length, and continues the numbering with round r = 1 + the largest round recorded in their
metadata: round r drives with ``jax.random.fold_in(key(seed), r)``, so no episode of an earlier round is
ever simulated again.
"""

from __future__ import annotations

import dataclasses
import json
import re
import sys
import time
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np

from feelwm_jax.data import mcap_io
from feelwm_jax.data.mcap_io import EpisodeError, EpisodeRecord
from feelwm_jax.schema import ROBOTS, robot_schema
from feelwm_jax.sim.env import BatchedEnv, EnvConfig, RoughTerrainEnv
from feelwm_jax.sim.explore import ExploreConfig, explore_action, init_policy_batch, make_drive_chunk

EPISODE_GLOB = "episode_*.mcap"
_EPISODE_RE = re.compile(r"^episode_(\d{5,})\.mcap$")
POSITIVE_WINDOW_S = 1.0  # the failure-label interval the summary reports the positive rate for


class CollectError(RuntimeError):
    """The output folder cannot be resumed (foreign or unreadable episodes)."""


def episode_path(out, episode_id: int) -> Path:
    return Path(out) / f"episode_{episode_id:05d}.mcap"


def existing_episodes(out) -> dict[int, Path]:
    """Complete episode files in ``out`` by id (temporary files never match)."""
    found = {}
    for p in Path(out).glob(EPISODE_GLOB):
        m = _EPISODE_RE.match(p.name)
        if m:
            found[int(m.group(1))] = p
    return dict(sorted(found.items()))


def versions() -> dict:
    out = {}
    for pkg in ("feelwm_jax", "mujoco", "mujoco-mjx", "jax", "mcap", "mcap-ros2-support"):
        try:
            out[pkg] = importlib_metadata.version(pkg)
        except importlib_metadata.PackageNotFoundError:
            out[pkg] = "unknown"
    return out


def positive_samples(num_samples: int, failure_times, sample_dt: float = 0.01,
                     window_s: float = POSITIVE_WINDOW_S) -> int:
    """100 Hz samples (at k * dt, k = 1..S) lying within ``window_s`` before, or at, any failure time."""
    t = (np.arange(num_samples) + 1) * sample_dt
    pos = np.zeros(num_samples, bool)
    for tf in failure_times:
        pos |= (t >= tf - window_s - 1e-9) & (t <= tf + 1e-9)
    return int(pos.sum())


# ------------------------------------------------------------------------------- splitting the streams


@dataclass
class _WorldBuffer:
    """The control steps logged so far of one world's running episode (lists of per-chunk slices)."""

    parts: list = field(default_factory=list)

    def add(self, log: dict, w: int, start: int, stop: int) -> None:
        if stop > start:
            self.parts.append({k: v[start:stop, w].copy() for k, v in log.items()})

    def take(self) -> dict:
        steps = {k: np.concatenate([p[k] for p in self.parts]) for k in self.parts[0]}
        self.parts = []
        return steps


def split_chunk(buffers: list[_WorldBuffer], log: dict) -> list[tuple[int, int, dict]]:
    """Feed one chunk's log ([T, B, ...] per field) into the worlds' buffers and return the episodes that
    ended in it as (step, world, steps), ordered by step then world; what follows the last ``done`` of a
    world stays buffered as its running episode."""
    t_len = log["done"].shape[0]
    ends = sorted((int(t), int(w)) for t, w in zip(*np.nonzero(log["done"]), strict=True))
    cursor = [0] * len(buffers)
    out = []
    for t, w in ends:
        buffers[w].add(log, w, cursor[w], t + 1)
        cursor[w] = t + 1
        out.append((t, w, buffers[w].take()))
    for w, buf in enumerate(buffers):
        buf.add(log, w, cursor[w], t_len)
    return out


def episode_record(steps: dict, meta: dict, control_dt: float, substeps: int, episode_seconds: float,
                   route_names) -> EpisodeRecord:
    """An EpisodeRecord from one episode's control steps (the chunk log's fields, [A, ...] for A steps)."""
    a = len(steps["done"])
    sample_dt = control_dt / substeps
    t_end = float(steps["time"][-1])
    if abs(t_end - a * control_dt) > 0.5 * sample_dt or not steps["done"][-1] or steps["done"][:-1].any():
        raise RuntimeError(f"episode split is inconsistent: {a} steps but episode time {t_end:.3f} s")
    failed, ftime = steps["failed"][-1], steps["failure_time"][-1]
    # The env accumulates time in float32; a failure happens at a physics step, so snap it to that sample.
    kinds = mcap_io.record_schema(meta).failures
    failures = [(k, round(round(float(ftime[i]) / sample_dt) * sample_dt, 9)) for i, k in enumerate(kinds)
                if failed[i]]
    if failures:
        end_reason = min(failures, key=lambda kt: kt[1])[0]
    elif steps["arrived"][-1]:
        end_reason = "arrived"
    elif t_end >= episode_seconds - 0.5 * sample_dt:  # the env's own test: its float32 clock drifts
        end_reason = "timeout"
    else:
        end_reason = "left_map"
    meta = dict(meta, route=route_names[int(steps["route"][-1])], world_episode=int(steps["episode"][-1]),
                duration_s=f"{a * control_dt:.3f}", sample_hz=f"{1.0 / sample_dt:g}", camera_hz=f"{1.0 / control_dt:g}")
    return EpisodeRecord(
        meta=meta,
        sample_times=(np.arange(a * substeps) + 1) * sample_dt,
        samples=steps["samples"].reshape(a * substeps, -1).astype(np.float32),
        positions=steps["substep_xyz"].reshape(a * substeps, 3),
        frame_times=(np.arange(a) + 1) * control_dt,
        rgb=steps["rgb"], depth=steps["depth"],
        action_times=np.arange(a) * control_dt,
        actions=steps["action"].astype(np.float32), commands=steps["command"].astype(np.float32),
        failures=failures, end_reason=end_reason)


@lru_cache(maxsize=2)
def _drive_program(env_cfg, num_worlds: int, steps: int, explore: ExploreConfig):
    """The batched env and its compiled chunk, cached so that a rerun in the same process (resume)
    reuses the compilation."""

    benv = BatchedEnv(RoughTerrainEnv(env_cfg, num_worlds=num_worlds))
    policy = lambda p, s: explore_action(benv.env, explore, p, s)
    return benv, make_drive_chunk(benv, steps, policy=policy, render=True)


# ----------------------------------------------------------------------------------------------- resume


def _line_offset(meta: dict) -> str:
    """The exploratory policy's line offset an episode was collected with (0 for files written before it)."""
    return f"{float(json.loads(meta.get('policy_config') or '{}').get('line_offset', 0.0)):g}"


def _start_yaw(meta: dict) -> str:
    """The start-heading noise an episode was collected with (EnvConfig's default for files written before)."""
    env = json.loads(meta.get("env_config") or "{}")
    return f"{float(env.get('start_noise_yaw', EnvConfig.start_noise_yaw)):g}"


def scan_folder(out, robot: str, start: str, episode_seconds: float,
                line_offset: float = 0.0, start_yaw: float = EnvConfig.start_noise_yaw) -> tuple[dict[int, dict], int]:
    """Metadata of the complete episodes in ``out`` and the number of stale temporary files removed.
    Raises CollectError for an unreadable file or one collected with other settings (a resume with another
    ``line_offset`` or ``start_yaw`` would mix two data distributions in one folder)."""
    out = Path(out)
    stale = list(out.glob(f"{mcap_io.TMP_PREFIX}episode_*{mcap_io.TMP_SUFFIX}"))
    for p in stale:
        p.unlink(missing_ok=True)
    metas = {}
    for eid, p in existing_episodes(out).items():
        try:
            m = mcap_io.read_metadata(p)
        except EpisodeError as e:
            raise CollectError(f"cannot resume into {out}: {e}; move the file away to continue") from e
        want = {"robot": robot, "start": start, "episode_seconds": f"{episode_seconds:g}",
                "line_offset": f"{line_offset:g}", "start_yaw": f"{start_yaw:g}"}
        got = {**{k: m.get(k) for k in want}, "line_offset": _line_offset(m), "start_yaw": _start_yaw(m)}
        if got != want:
            raise CollectError(f"cannot resume into {out}: {p.name} was collected with {got}, this run asks for "
                               f"{want}; choose another --out")
        metas[eid] = m
    return metas, len(stale)


def summarize(metas: dict[int, dict]) -> dict:
    """Episodes, end reasons, failure counts and the positive-sample rate over episodes' metadata."""
    schemas = {mcap_io.record_schema(m).name for m in metas.values()} or {"husky"}
    fails = {k: 0 for r in sorted(schemas) for k in robot_schema(r).failures}
    reasons: dict[str, int] = {}
    samples = positives = 0
    seconds = 0.0
    for m in metas.values():
        flist = json.loads(m.get("failures", "[]"))
        for kind, _ in flist:
            fails[kind] = fails.get(kind, 0) + 1
        reasons[m.get("end_reason", "?")] = reasons.get(m.get("end_reason", "?"), 0) + 1
        n = int(m.get("num_samples", 0))
        samples += n
        positives += positive_samples(n, [t for _, t in flist], 1.0 / float(m.get("sample_hz", 100)))
        seconds += float(m.get("duration_s", 0.0))
    return {"episodes": len(metas), "end_reasons": dict(sorted(reasons.items())), "failures": fails,
            "episodes_with_failure": sum(1 for m in metas.values() if json.loads(m.get("failures", "[]"))),
            "samples": samples, "episode_seconds_total": round(seconds, 2),
            "positive_fraction_1s": positives / samples if samples else 0.0}


# ----------------------------------------------------------------------------------------------- collect


def _bar(done: int, total: int, width: int = 24) -> str:
    k = int(width * min(done, total) / max(total, 1))
    return "[" + "#" * k + "." * (width - k) + "]"


def collect(out, episodes: int, seconds: float, route: str = "all", robot: str = "husky", num_worlds: int = 8,
            seed: int = 0, chunk_seconds: float = 2.0, log=None, explore: ExploreConfig | None = None,
            start_yaw: float = EnvConfig.start_noise_yaw) -> dict:
    """Collect until ``out`` holds ``episodes`` complete episode files, each world starting on ``route`` (or
    a random route of the map: "all") turned from the line's heading by up to ``start_yaw`` rad (uniform) and
    driven by the exploratory policy ``explore`` (default settings when None); returns the summary dict."""

    if robot not in ROBOTS:  # the robots whose episodes mcap_io writes and reads
        raise CollectError(f"unknown robot {robot!r}; recordable: {', '.join(ROBOTS)}")
    if log is None:
        log = _progress_printer()
    explore = ExploreConfig() if explore is None else explore
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if not 0 <= start_yaw <= np.pi:
        raise CollectError(f"start_yaw must lie in [0, pi] rad, got {start_yaw}")
    metas, stale = scan_folder(out, robot, route, seconds, explore.line_offset, start_yaw)
    existing = len(metas)
    rounds = [int(m.get("round", 0)) for m in metas.values()]
    rnd = max(rounds) + 1 if rounds else 0
    next_id = max(metas) + 1 if metas else 0
    env_cfg = EnvConfig(start=route, episode_seconds=seconds, robot=robot, start_noise_yaw=float(start_yaw))
    base_meta = {
        "robot": robot, "world": env_cfg.world, "start": route, "episode_seconds": f"{seconds:g}",
        "seed": str(seed), "round": str(rnd), "worlds": str(num_worlds), "policy": "explore",
        "policy_config": json.dumps(dataclasses.asdict(explore)),
        "env_config": json.dumps(dataclasses.asdict(env_cfg)), "versions": json.dumps(versions()),
    }
    new_metas: dict[int, dict] = {}
    sim_steps = 0
    run = {"stale_temp_files_removed": stale, "existing_episodes": existing, "round": rnd}
    if existing < episodes:
        import jax

        dt = env_cfg.control_dt
        per_chunk = max(1, int(round(chunk_seconds / dt)))
        benv, chunk = _drive_program(env_cfg, num_worlds, per_chunk, explore)
        env = benv.env
        k_env, k_pol = jax.random.split(jax.random.fold_in(jax.random.key(seed), rnd))
        state = benv.reset_keys(k_env)
        pstate = init_policy_batch(k_pol, num_worlds)
        buffers = [_WorldBuffer() for _ in range(num_worlds)]
        failures_seen = 0
        first_chunk_s, write_s = None, 0.0
        log(f"[collect] {existing}/{episodes} episodes in {out} (round {rnd}, seed {seed}); "
            f"{num_worlds} worlds, {seconds:g} s episodes on {route}; the first chunk compiles", final=True)
        while existing + len(new_metas) < episodes:
            tc = time.perf_counter()
            state, pstate, lg = chunk(state, pstate)
            lg = jax.device_get(lg)
            if first_chunk_s is None:
                first_chunk_s = time.perf_counter() - tc
            sim_steps += per_chunk
            for _, w, steps in split_chunk(buffers, lg):
                if existing + len(new_metas) >= episodes:
                    break  # enough: the later episodes of this chunk are dropped
                failures_seen += int(steps["failed"][-1].any())
                meta = dict(base_meta, episode_id=str(next_id), world_index=str(w))
                rec = episode_record(steps, meta, dt, env.cfg.substeps, seconds, env.route_names)
                tw = time.perf_counter()
                mcap_io.write_episode(episode_path(out, next_id), rec)
                write_s += time.perf_counter() - tw
                new_metas[next_id] = {**rec.meta, "end_reason": rec.end_reason, "num_samples": str(rec.num_samples),
                                      "failures": json.dumps([[k, t] for k, t in rec.failures])}
                next_id += 1
            n = existing + len(new_metas)
            log(f"[collect] {_bar(n, episodes)} {n}/{episodes} episodes | sim {sim_steps * dt:6.1f} s x {num_worlds} "
                f"worlds | wall {time.perf_counter() - t0:6.1f} s | failures {failures_seen}", final=n >= episodes)
        run.update(first_chunk_s=round(first_chunk_s or 0.0, 1), write_s=round(write_s, 1))
    run.update(new_episodes=len(new_metas), sim_seconds_per_world=round(sim_steps * env_cfg.control_dt, 2),
               wall_s=round(time.perf_counter() - t0, 1),
               new_episode_id_range=[min(new_metas), max(new_metas)] if new_metas else [])
    summary = {"out": str(out), **summarize({**metas, **new_metas}), "this_run": run,
               "this_run_summary": summarize(new_metas)}
    (out / "collect_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _progress_printer(stream=None):
    """A progress line on stderr: rewritten in place on a terminal, one line per update otherwise."""
    stream = stream or sys.stderr
    tty = stream.isatty()

    def log(msg: str, final: bool = False) -> None:
        if tty:
            stream.write("\r\x1b[2K" + msg + ("\n" if final else ""))
        else:
            stream.write(msg + "\n")
        stream.flush()

    return log
