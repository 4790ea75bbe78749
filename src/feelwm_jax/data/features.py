"""The physical future as training targets: the paper's four proprioceptive channels and failure labels.

Everything here runs on host arrays (numpy) once, when a dataset is built, so it is not jitted.

Shapes: S samples of the 100 Hz proprio stream, C = 21 channels (``PROPRIO_CHANNELS`` of
``feelwm_jax.sim.env``), K target steps, P = 4 target channels, F feet, J joints, W the window.

Targets (paper, "Defining the physical future", Eq. 3) are statistics over a window of ``window``
samples (0.5 s at 100 Hz) centred on the target sample ``c``: the samples ``c - window // 2`` up to
``c - window // 2 + window - 1`` (for the default, even window: ``c - 25 ... c + 24``). Standard
deviations and variances are population ones (ddof = 0) over the window; overlines are window means.

* roughness = std(a_z), a_z the IMU's body-frame vertical specific force (``acc_z``, gravity included;
  a constant offset does not change a std).
* angular instability = sqrt(var(omega_roll) + var(omega_pitch)), with the roll and pitch rates taken
  as the body rates ``gyro_x`` and ``gyro_y`` (not the Euler-angle rates; the two agree at small tilt).
* slip = (mean v_w - mean v_g) / max(mean v_w, mean v_g, eps), with the wheel speed per sample
  v_w = mean over the four wheels of |wheel_vel| * wheel_radius and v_g = ``ground_speed``. 0 for pure
  rolling, 1 for wheels spinning under a body at rest, negative when the body slides faster than the
  wheels turn (down to -1 for locked wheels).
* slope = mean(v_g * sin(theta)), theta the nose-UP pitch. Our ``pitch`` channel is positive nose DOWN
  (ZYX Euler angles of a forward-x, up-z body), so theta = -pitch: climbing gives a positive slope, a
  proxy for the vertical speed.

A window is valid only when it lies inside the series and every value it reads is finite; invalid rows
hold 0, never NaN. Non-finite values in channels a target does not read (yaw, wheel torques, ...) do not
invalidate it, so a log lacking such a channel loses no windows.

The legged robot (``schema.ANYMAL``) has no wheels: its five targets are roughness, angular instability
and slope as above, ``foot_slip`` (``foot_slip``: the mean horizontal speed of the feet in contact) and
``cost_of_transport`` (``cost_of_transport``); ``physical_targets`` computes a robot's set.

Failure labels: ``failure_labels`` (simulation: unsafe within ``interval`` seconds before a failure) and
``hazard_labels`` (real logs: a recorded hazard signal above a threshold).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from feelwm_jax.schema import ANYMAL, LEGS, PROPRIO_CHANNELS, TARGET_NAMES, RobotSchema, robot_schema

_CH = {name: i for i, name in enumerate(PROPRIO_CHANNELS)}
_WHEELS = [_CH[f"wheel_vel_{w}"] for w in ("fl", "fr", "rl", "rr")]

# The proprio channels each target reads: a log without one of them cannot supervise that target.
TARGET_INPUTS = {
    "roughness": ("acc_z",),
    "angular_instability": ("gyro_x", "gyro_y"),
    "slip": tuple(PROPRIO_CHANNELS[i] for i in _WHEELS) + ("ground_speed",),
    "slope": ("ground_speed", "pitch"),
}


_LEGGED_INPUTS = {
    "roughness": ("acc_z",),
    "angular_instability": ("gyro_x", "gyro_y"),
    "foot_slip": tuple(f"contact_{leg}" for leg in LEGS) + tuple(f"foot_v{a}_{leg}" for leg in LEGS for a in "xy"),
    "slope": ("ground_speed", "pitch"),
    "cost_of_transport": tuple(c for c in ANYMAL.proprio_channels if c.startswith(("tau_", "qd_"))) + ("ground_speed",),
}


def target_inputs(robot: str = "husky") -> dict[str, tuple[str, ...]]:
    """The proprio channels each of a robot's targets reads."""
    return _LEGGED_INPUTS if robot_schema(robot).name == "anymal" else TARGET_INPUTS


def available_targets(missing_channels: Sequence[str], robot: str = "husky") -> tuple[str, ...]:
    """The targets (the robot's ``targets`` order) whose every input channel is present."""
    schema = robot_schema(robot)
    unknown = set(missing_channels) - set(schema.proprio_channels)
    if unknown:
        raise ValueError(f"unknown proprio channels {sorted(unknown)}")
    inputs = target_inputs(robot)
    return tuple(n for n in schema.targets if not set(inputs[n]) & set(missing_channels))

# Centres processed per chunk: bounds the gathered [chunk, C, W] copy (~10 MB for C = 6, W = 50).
_CHUNK = 4096


# ----------------------------------------------------------------------------------------------------
# Windows


def _check_window(window) -> int:
    if int(window) != window or window < 1:
        raise ValueError(f"window must be a positive integer number of samples, got {window!r}")
    return int(window)


def _check_centers(centers) -> np.ndarray:
    centers = np.asarray(centers)
    if centers.ndim != 1:
        raise ValueError(f"centers must have shape [K] (sample indices), got {centers.shape}")
    if centers.size and not np.issubdtype(centers.dtype, np.integer):
        raise ValueError(f"centers must be integer sample indices [K], got dtype {centers.dtype}")
    return centers.astype(np.int64)


def _window_reduce(
    series: np.ndarray,
    finite: np.ndarray,
    centers,
    window,
    reduce: Callable[[np.ndarray], np.ndarray],
    num_out: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Applies ``reduce`` ([k, C, W] float64 -> [k, num_out]) to the valid windows centred on ``centers``.

    series: [S, C] per-sample values (non-finite entries may hold anything); finite: [S] bool, whether
    every value sample s contributes is finite. Returns (targets float32 [K, num_out], valid bool [K]).
    """
    window = _check_window(window)
    centers = _check_centers(centers)
    num_samples = series.shape[0]
    starts = centers - window // 2
    in_range = (starts >= 0) & (starts + window <= num_samples)
    # Non-finite samples per window from a prefix count: O(S) whatever K is.
    bad = np.concatenate([[0], np.cumsum(~finite, dtype=np.int64)])
    s = np.clip(starts, 0, max(num_samples - window, 0))
    valid = in_range & (bad[np.minimum(s + window, num_samples)] - bad[s] == 0)

    out = np.zeros((len(centers), num_out), np.float32)
    idx = np.flatnonzero(valid)
    if idx.size:
        clean = np.where(finite[:, None], series, 0.0).astype(np.float64)
        views = sliding_window_view(clean, window, axis=0)  # [S - W + 1, C, W], no copy
        for lo in range(0, idx.size, _CHUNK):
            rows = idx[lo : lo + _CHUNK]
            out[rows] = reduce(views[starts[rows]])
    return out, valid


# ----------------------------------------------------------------------------------------------------
# Wheeled targets (Eq. 3)


def window_targets(
    samples, centers, window: int = 50, wheel_radius: float = 0.165, eps: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """The four physical target channels over windows centred on ``centers``.

    Args:
      samples: [S, 21] proprio samples at 100 Hz, channels in ``PROPRIO_CHANNELS`` order.
      centers: int [K] sample index of each target step.
      window: samples per window (50 = 0.5 s); it covers ``c - window // 2 ... c - window // 2 + window - 1``.
      wheel_radius: m, turns wheel rates (rad/s) into wheel speeds.
      eps: m/s, floor of the slip denominator (slip is 0 when the robot neither moves nor turns its wheels).

    Returns:
      targets: float32 [K, 4] in ``TARGET_NAMES`` order (roughness, angular_instability, slip, slope),
        0 where not valid.
      valid: bool [K], False where the window runs past either end of the series or a value it reads
        (acc_z, gyro_x, gyro_y, pitch, the four wheel rates, ground_speed) is not finite.
    """
    samples = np.asarray(samples)
    if samples.ndim != 2 or samples.shape[1] != len(PROPRIO_CHANNELS):
        raise ValueError(
            f"samples must have shape [S, {len(PROPRIO_CHANNELS)}] (PROPRIO_CHANNELS), got {samples.shape}"
        )
    if not wheel_radius > 0 or not eps > 0:
        raise ValueError(f"wheel_radius and eps must be positive, got {wheel_radius}, {eps}")
    x = samples.astype(np.float64)
    a_z = x[:, _CH["acc_z"]]
    roll_rate = x[:, _CH["gyro_x"]]
    pitch_rate = x[:, _CH["gyro_y"]]
    v_w = np.abs(x[:, _WHEELS]).mean(axis=1) * wheel_radius
    v_g = x[:, _CH["ground_speed"]]
    theta = -x[:, _CH["pitch"]]  # nose-up pitch: climbing is positive
    with np.errstate(invalid="ignore", over="ignore"):
        series = np.stack([a_z, roll_rate, pitch_rate, v_w, v_g, v_g * np.sin(theta)], axis=1)  # [S, 6]
        finite = np.isfinite(series).all(axis=1)

    def reduce(w):  # [k, 6, W] -> [k, 4]
        rough = w[:, 0].std(axis=-1)
        ang = np.sqrt(w[:, 1].var(axis=-1) + w[:, 2].var(axis=-1))
        vw, vg = w[:, 3].mean(axis=-1), w[:, 4].mean(axis=-1)
        slip = (vw - vg) / np.maximum(np.maximum(vw, vg), eps)
        slope = w[:, 5].mean(axis=-1)
        return np.stack([rough, ang, slip, slope], axis=1)

    return _window_reduce(series, finite, centers, window, reduce, len(TARGET_NAMES))


# ----------------------------------------------------------------------------------------------------
# Legged hooks (same window and validity convention; one channel each, returned as [K])


def foot_slip(foot_velocities, contacts, centers, window: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Mean horizontal speed of the feet in contact over each window (m/s; 0 for feet that stick).

    Args:
      foot_velocities: [S, F, 3] world-frame foot velocities (z up).
      contacts: bool [S, F], whether each foot touches the ground.
      centers, window: as in ``window_targets``.

    Returns:
      targets float32 [K], valid bool [K]. The mean runs over every (sample, foot) pair in contact; a
      window with no contact at all (a flight phase) is invalid, as is one in which a foot in contact
      has a non-finite velocity (velocities of feet in the air are not read).
    """
    vel = np.asarray(foot_velocities)
    contacts = np.asarray(contacts)
    if vel.ndim != 3 or vel.shape[2] != 3:
        raise ValueError(f"foot_velocities must have shape [S, F, 3], got {vel.shape}")
    if contacts.shape != vel.shape[:2]:
        raise ValueError(f"contacts must have shape [S, F] = {vel.shape[:2]}, got {contacts.shape}")
    contacts = contacts.astype(bool)
    with np.errstate(invalid="ignore", over="ignore"):
        speed = np.hypot(vel[..., 0].astype(np.float64), vel[..., 1].astype(np.float64))  # [S, F]
        read = np.where(contacts, speed, 0.0)
        finite = np.isfinite(read).all(axis=1)
    series = np.stack([read.sum(axis=1), contacts.sum(axis=1)], axis=1)  # [S, 2]: speed sum, contact count

    def reduce(w):  # [k, 2, W] -> [k, 2]: mean speed in contact, contact count
        n = w[:, 1].sum(axis=-1)
        return np.stack([w[:, 0].sum(axis=-1) / np.maximum(n, 1.0), n], axis=1)

    out, valid = _window_reduce(series, finite, centers, window, reduce, 2)
    valid &= out[:, 1] > 0
    return np.where(valid, out[:, 0], 0.0).astype(np.float32), valid


def cost_of_transport(
    joint_torques,
    joint_velocities,
    mass: float,
    ground_speed,
    centers,
    window: int = 50,
    g: float = 9.81,
    eps: float = 1e-3,
) -> tuple[np.ndarray, np.ndarray]:
    """Mechanical cost of transport: mean(sum_j |tau_j * qdot_j|) / (mass * g * max(mean v_g, eps)).

    Args:
      joint_torques, joint_velocities: [S, J] (Nm, rad/s).
      mass: kg, the robot's mass; g: m/s^2.
      ground_speed: [S] m/s, horizontal world speed.
      centers, window: as in ``window_targets``; eps: m/s, floor of the speed (standing still is costly,
        not infinite).

    Returns:
      targets float32 [K] (dimensionless), valid bool [K].
    """
    tau = np.asarray(joint_torques)
    qdot = np.asarray(joint_velocities)
    v_g = np.asarray(ground_speed)
    if tau.ndim != 2:
        raise ValueError(f"joint_torques must have shape [S, J], got {tau.shape}")
    if qdot.shape != tau.shape:
        raise ValueError(f"joint_velocities must have shape [S, J] = {tau.shape}, got {qdot.shape}")
    if v_g.shape != tau.shape[:1]:
        raise ValueError(f"ground_speed must have shape [S] = {tau.shape[:1]}, got {v_g.shape}")
    if not mass > 0 or not g > 0 or not eps > 0:
        raise ValueError(f"mass, g and eps must be positive, got {mass}, {g}, {eps}")
    with np.errstate(invalid="ignore", over="ignore"):
        power = np.abs(tau.astype(np.float64) * qdot).sum(axis=1)  # [S] W
        series = np.stack([power, v_g.astype(np.float64)], axis=1)
        finite = np.isfinite(series).all(axis=1)

    def reduce(w):  # [k, 2, W] -> [k, 1]
        p, v = w[:, 0].mean(axis=-1), w[:, 1].mean(axis=-1)
        return (p / (mass * g * np.maximum(v, eps)))[:, None]

    out, valid = _window_reduce(series, finite, centers, window, reduce, 1)
    return out[:, 0], valid


def legged_targets(samples, centers, window: int = 50, mass: float = 44.96) -> tuple[np.ndarray, np.ndarray]:
    """The legged robot's five targets (``ANYMAL.targets``) over windows centred on ``centers``.

    Args:
      samples: [S, 65] proprio samples in ``ANYMAL.proprio_channels`` order.
      mass: kg, the robot's mass (the cost of transport's weight; ``sim.locomotion.TRUNK_MASS_TOTAL``).

    Returns:
      targets float32 [K, 5] (roughness, angular_instability, foot_slip, slope, cost_of_transport), 0 where
      not valid; valid bool [K]: every one of the five is (a window without a foot in contact is not).
    """
    x = np.asarray(samples)
    c = len(ANYMAL.proprio_channels)
    if x.ndim != 2 or x.shape[1] != c:
        raise ValueError(f"samples must have shape [S, {c}] (ANYMAL.proprio_channels), got {x.shape}")
    ch = ANYMAL.index
    x = x.astype(np.float64)
    a_z, v_g, theta = x[:, ch("acc_z")], x[:, ch("ground_speed")], -x[:, ch("pitch")]
    with np.errstate(invalid="ignore", over="ignore"):
        series = np.stack([a_z, x[:, ch("gyro_x")], x[:, ch("gyro_y")], v_g * np.sin(theta)], axis=1)
        finite = np.isfinite(series).all(axis=1)

    def reduce(w):  # [k, 4, W] -> [k, 3]: roughness, angular instability, slope
        return np.stack([w[:, 0].std(axis=-1), np.sqrt(w[:, 1].var(axis=-1) + w[:, 2].var(axis=-1)),
                         w[:, 3].mean(axis=-1)], axis=1)

    base, ok = _window_reduce(series, finite, centers, window, reduce, 3)
    v0, c0 = ch(f"foot_vx_{LEGS[0]}"), ch(f"contact_{LEGS[0]}")
    slip, ok_slip = foot_slip(x[:, v0:v0 + 12].reshape(-1, 4, 3), x[:, c0:c0 + 4] > 0.5, centers, window)
    t0, q0 = ch(f"tau_{ANYMAL.joints[0]}"), ch(f"qd_{ANYMAL.joints[0]}")
    cot, ok_cot = cost_of_transport(x[:, t0:t0 + 12], x[:, q0:q0 + 12], mass, v_g, centers, window)
    valid = ok & ok_slip & ok_cot
    out = np.stack([base[:, 0], base[:, 1], slip, base[:, 2], cot], axis=1).astype(np.float32)
    return np.where(valid[:, None], out, 0.0).astype(np.float32), valid


def physical_targets(schema: RobotSchema, samples, centers, window: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """A robot's targets (``schema.targets`` order) and their validity: ``window_targets`` for the wheeled
    robot, ``legged_targets`` for the legged one."""
    if schema.name == "anymal":
        return legged_targets(samples, centers, window)
    return window_targets(samples, centers, window=window)


# ----------------------------------------------------------------------------------------------------
# Standardisation


@dataclasses.dataclass(frozen=True, eq=False)  # eq would compare arrays elementwise
class ZScore:
    """Per-channel standardisation of the targets: z = (targets - mean) / std.

    mean, std: float32 [P]; names: the P channel names (``TARGET_NAMES`` for the wheeled targets).
    """

    mean: np.ndarray
    std: np.ndarray
    names: tuple[str, ...] = TARGET_NAMES

    def __post_init__(self):
        mean = np.asarray(self.mean, np.float32).reshape(-1)
        std = np.asarray(self.std, np.float32).reshape(-1)
        names = tuple(str(n) for n in self.names)
        if not (mean.shape == std.shape == (len(names),)):
            raise ValueError(
                f"mean and std must have shape [P] = [{len(names)}] (one per name), got {mean.shape}, {std.shape}"
            )
        if not (np.all(np.isfinite(mean)) and np.all(std > 0) and np.all(np.isfinite(std))):
            raise ValueError(f"mean must be finite and std positive and finite, got {mean}, {std}")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)
        object.__setattr__(self, "names", names)

    def _check(self, x):
        if x.shape[-1:] != self.mean.shape:
            raise ValueError(f"targets must have shape [..., {len(self.names)}], got {x.shape}")

    def apply(self, targets):
        """[..., P] raw targets -> z-scores (numpy or jax arrays; rows that were not valid are not masked)."""
        self._check(targets)
        return (targets - self.mean) / self.std

    def invert(self, z):
        """[..., P] z-scores (e.g. predictions) -> targets in physical units."""
        self._check(z)
        return z * self.std + self.mean

    def to_dict(self) -> dict:
        """A JSON-ready dict: {"names": [...], "mean": [...], "std": [...]} (exact float32 round trip)."""
        return {"names": list(self.names), "mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> ZScore:
        return cls(mean=d["mean"], std=d["std"], names=tuple(d["names"]))


def fit_zscore(targets, valid, names: Sequence[str] = TARGET_NAMES, eps: float = 1e-6) -> ZScore:
    """Mean and (population) std of each channel over the valid rows; std floored at ``eps``.

    targets: [K, P]; valid: bool [K]. Raises ValueError when no row is valid.
    """
    targets = np.asarray(targets)
    valid = np.asarray(valid)
    if targets.ndim != 2 or targets.shape[1] != len(names):
        raise ValueError(f"targets must have shape [K, {len(names)}], got {targets.shape}")
    if valid.shape != targets.shape[:1]:
        raise ValueError(f"valid must have shape [K] = {targets.shape[:1]}, got {valid.shape}")
    rows = targets[valid.astype(bool)].astype(np.float64)
    if rows.shape[0] == 0:
        raise ValueError("fit_zscore needs at least one valid row")
    return ZScore(mean=rows.mean(axis=0), std=np.maximum(rows.std(axis=0), eps), names=tuple(names))


# ----------------------------------------------------------------------------------------------------
# Failure labels


def failure_labels(times, failure_times: Sequence[float], interval: float = 1.0, tol: float = 1e-6) -> np.ndarray:
    """Unsafe steps: those within ``interval`` seconds before (or at) a failure, 0 <= t_fail - t <= interval.

    The default interval of 1.0 s matches the paper's physical supervision horizon H_p = 1 s: the failure
    head is trained to flag the steps from which a failure lies within the horizon its physical losses
    cover. The paper calls the interval "predefined" without a value, so it is an argument. Steps after a
    failure are safe. ``tol`` (s) widens both bounds so that times rounded to float32 (as the simulator
    records them) still land on the intended side; it is far below one 10 ms sample.

    Args:
      times: [K] seconds of each step.
      failure_times: seconds of each failure in the same clock (any order; may be empty).
      interval: seconds, >= 0.

    Returns:
      bool [K]. NaN times are safe.
    """
    times = np.asarray(times, np.float64)
    fails = np.sort(np.asarray(failure_times, np.float64).reshape(-1))
    if times.ndim != 1:
        raise ValueError(f"times must have shape [K], got {times.shape}")
    if not np.all(np.isfinite(fails)):
        raise ValueError(f"failure_times must be finite, got {fails}")
    if not interval >= 0 or not tol >= 0:
        raise ValueError(f"interval and tol must be >= 0, got {interval}, {tol}")
    if fails.size == 0:
        return np.zeros(times.shape, bool)
    # The first failure at or after t (within tol) is the only one that can make t unsafe.
    nxt = np.searchsorted(fails, times - tol, side="left")
    has = nxt < fails.size
    gap = fails[np.minimum(nxt, fails.size - 1)] - times
    with np.errstate(invalid="ignore"):
        return has & (gap <= interval + tol)


def hazard_labels(signal, threshold: float) -> np.ndarray:
    """Unsafe steps of a real log from its recorded hazard signal: signal > threshold.

    signal: [K]. Returns bool [K]; a NaN (missing) signal counts as safe (False).
    """
    signal = np.asarray(signal, np.float64)
    if signal.ndim != 1:
        raise ValueError(f"signal must have shape [K], got {signal.shape}")
    with np.errstate(invalid="ignore"):
        return signal > threshold
