"""Physical targets and failure labels on signals with known answers."""

import json
import math

import numpy as np
import pytest

from feelwm_jax.data import features
from feelwm_jax.schema import PROPRIO_CHANNELS

RATE = 100.0  # Hz
R = 0.165  # m, wheel radius
CH = {name: i for i, name in enumerate(PROPRIO_CHANNELS)}
WHEELS = ("wheel_vel_fl", "wheel_vel_fr", "wheel_vel_rl", "wheel_vel_rr")


def make_samples(num: int = 400, **channels) -> np.ndarray:
    """[S, 21] zeros with the named channels set (scalars or [S] arrays)."""
    x = np.zeros((num, len(CH)))
    for name, value in channels.items():
        x[:, CH[name]] = value
    return x


def t_of(num: int = 400) -> np.ndarray:
    return np.arange(num) / RATE


def test_roughness_of_a_sinusoid():
    amp = 0.7
    # 10 Hz: 10 samples a period, so the 50-sample window holds five whole periods at any phase.
    s = make_samples(acc_z=9.81 + amp * np.sin(2 * np.pi * 10.0 * t_of() + 0.4), acc_x=3 * np.sin(t_of() * 50))
    targets, valid = features.window_targets(s, np.array([25, 101, 237, 374]))
    assert valid.all() and targets.dtype == np.float32 and targets.shape == (4, 4)
    np.testing.assert_allclose(targets[:, 0], amp / math.sqrt(2), rtol=1e-6)
    np.testing.assert_allclose(targets[:, 1:], 0.0, atol=1e-7)  # nothing else moves


def test_angular_instability_of_sinusoidal_rates():
    a1, a2 = 0.5, 1.2
    t = t_of()
    # 4 Hz (25 samples a period, two in the window) and 10 Hz; gyro_z (yaw rate) must not count.
    s = make_samples(
        gyro_x=a1 * np.sin(2 * np.pi * 4.0 * t) + 0.3,
        gyro_y=a2 * np.cos(2 * np.pi * 10.0 * t + 0.3),
        gyro_z=2.0 * np.sin(2 * np.pi * 2.0 * t),
    )
    targets, valid = features.window_targets(s, np.array([50, 133, 300]))
    assert valid.all()
    np.testing.assert_allclose(targets[:, 1], math.sqrt(a1**2 / 2 + a2**2 / 2), rtol=1e-6)


@pytest.mark.parametrize(
    "wheels, ground, want",
    [
        ((2.0 / R,) * 4, 2.0, 0.0),  # pure rolling
        ((-2.0 / R,) * 4, 2.0, 0.0),  # pure rolling in reverse: wheel speeds are |omega| r
        ((4.0 / R, 4.0 / R, 0.0, 0.0), 2.0, 0.0),  # the mean over the four wheels, not the max
        ((5.0,) * 4, 0.0, 1.0),  # wheels spinning, body at rest
        ((1.0 / R,) * 4, 2.0, -0.5),  # sliding faster than the wheels turn: (1 - 2) / 2
        ((0.0,) * 4, 2.0, -1.0),  # locked wheels
        ((0.0,) * 4, 0.0, 0.0),  # at rest: eps keeps it finite
        ((2.2 / R,) * 4, 2.0, 0.2 / 2.2),  # mild spin
    ],
)
def test_slip(wheels, ground, want):
    s = make_samples(ground_speed=ground, **dict(zip(WHEELS, wheels, strict=True)))
    targets, valid = features.window_targets(s, np.array([100]), wheel_radius=R)
    assert valid.all()
    assert targets[0, 2] == pytest.approx(want, abs=1e-6)


def test_slip_uses_window_means():
    # Ground speed alternates 1 / 3 m/s (mean 2), wheels roll at a steady 2 m/s: the means agree, so slip 0
    # (a per-sample ratio averaged over the window would not be 0).
    s = make_samples(ground_speed=np.where(np.arange(400) % 2 == 0, 1.0, 3.0), **{w: 2.0 / R for w in WHEELS})
    targets, _ = features.window_targets(s, np.array([100]))
    assert targets[0, 2] == pytest.approx(0.0, abs=1e-6)


@pytest.mark.parametrize("pitch, sign", [(-0.2, 1.0), (0.2, -1.0)])
def test_slope_sign(pitch, sign):
    # Our pitch channel is positive nose DOWN; climbing (nose up, pitch < 0) must give a positive slope.
    s = make_samples(pitch=pitch, ground_speed=1.5)
    targets, _ = features.window_targets(s, np.array([100]))
    assert targets[0, 3] == pytest.approx(sign * 1.5 * math.sin(0.2), rel=1e-6)


def test_slope_is_the_mean_of_the_product():
    t = t_of()
    phase = 2 * np.pi * 10.0 * t
    v_g, theta = 1.0 + 0.5 * np.sin(phase), 0.3 * np.sin(phase)  # correlated: mean(v sin) != mean(v) sin(mean)
    s = make_samples(pitch=-theta, ground_speed=v_g)
    c = 200
    targets, _ = features.window_targets(s, np.array([c]))
    want = np.mean((v_g * np.sin(theta))[c - 25 : c + 25])
    assert want > 0.05
    assert targets[0, 3] == pytest.approx(want, rel=1e-6)


def test_window_is_centred_on_the_target_sample():
    # A unit spike in acc_z inside the 50 samples c - 25 ... c + 24 gives std sqrt(49) / 50; outside, 0.
    c, inside = 200, math.sqrt(49) / 50
    for offset, want in [(-26, 0.0), (-25, inside), (0, inside), (24, inside), (25, 0.0)]:
        a_z = np.zeros(400)
        a_z[c + offset] = 1.0
        targets, _ = features.window_targets(make_samples(acc_z=a_z), np.array([c]))
        assert targets[0, 0] == pytest.approx(want, abs=1e-7), offset


def test_windows_off_the_ends_are_invalid():
    s = make_samples(200, acc_z=np.random.default_rng(0).normal(size=200))
    centers = np.array([-5, 0, 24, 25, 100, 175, 176, 199, 1000])
    targets, valid = features.window_targets(s, centers)
    np.testing.assert_array_equal(valid, [False, False, False, True, True, True, False, False, False])
    assert np.all(targets[~valid] == 0) and np.all(targets[valid, 0] > 0)
    # A series shorter than one window has no valid window at all.
    _, valid = features.window_targets(make_samples(30), np.array([10, 15, 20]))
    assert not valid.any()


def test_non_finite_values_invalidate_their_windows_only():
    a_z = np.random.default_rng(1).normal(size=400)
    a_z[100] = np.nan
    gs = np.ones(400)
    gs[300] = np.inf
    torque = np.full(400, np.nan)  # a channel no target reads: must not invalidate anything
    s = make_samples(acc_z=a_z, ground_speed=gs, wheel_trq_fl=torque)
    centers = np.arange(25, 376)
    targets, valid = features.window_targets(s, centers)
    assert np.all(np.isfinite(targets))
    bad = ((centers >= 76) & (centers <= 125)) | ((centers >= 276) & (centers <= 325))  # c - 25 <= i <= c + 24
    np.testing.assert_array_equal(valid, ~bad)
    assert np.all(targets[~valid] == 0)


def reference_targets(s, c, window, radius):
    """Eq. 3 for one window, written out per window."""
    w = s[c - window // 2 : c - window // 2 + window]
    v_w = np.mean(np.abs(w[:, [CH[n] for n in WHEELS]]).mean(axis=1) * radius)
    v_g = np.mean(w[:, CH["ground_speed"]])
    return [
        np.std(w[:, CH["acc_z"]]),
        np.sqrt(np.var(w[:, CH["gyro_x"]]) + np.var(w[:, CH["gyro_y"]])),
        (v_w - v_g) / max(v_w, v_g, 1e-3),
        np.mean(w[:, CH["ground_speed"]] * np.sin(-w[:, CH["pitch"]])),
    ]


def random_samples(num, seed):
    s = np.random.default_rng(seed).normal(size=(num, 21))
    s[:, CH["ground_speed"]] = np.abs(s[:, CH["ground_speed"]])
    return s


def test_matches_a_per_window_loop_on_random_data():
    s = random_samples(3000, 2)
    centers = np.concatenate([np.random.default_rng(2).integers(0, 3000, size=40), [5, 19, 20, 2980, 2981, 2999]])
    targets, valid = features.window_targets(s, centers, window=40, wheel_radius=0.2)
    inside = (centers >= 20) & (centers <= 2980)
    assert 0 < inside.sum() < len(centers)
    np.testing.assert_array_equal(valid, inside)
    for k in np.flatnonzero(inside):
        np.testing.assert_allclose(targets[k], reference_targets(s, centers[k], 40, 0.2), rtol=1e-5, atol=1e-6)


def test_long_series_is_exact_across_chunks():
    """(Its speed is measured by benchmarks/features.py, not asserted here.)"""
    s = random_samples(100_000, 3)
    targets, valid = features.window_targets(s, np.arange(100_000))
    assert valid.sum() == 100_000 - 49 and targets.shape == (100_000, 4)
    for c in (25, 4120, 4121, 50_003, 99_975):  # the first rows of later chunks, and the last valid window
        np.testing.assert_allclose(targets[c], reference_targets(s, c, 50, R), rtol=1e-5, atol=1e-6)


def test_input_validation():
    with pytest.raises(ValueError, match=r"\[S, 21\]"):
        features.window_targets(np.zeros((100, 20)), np.array([50]))
    with pytest.raises(ValueError, match=r"\[K\]"):
        features.window_targets(np.zeros((100, 21)), np.array([[50]]))
    with pytest.raises(ValueError, match="integer"):
        features.window_targets(np.zeros((100, 21)), np.array([50.0]))
    with pytest.raises(ValueError, match=r"\[S, F, 3\]"):
        features.foot_slip(np.zeros((100, 4, 2)), np.ones((100, 4), bool), np.array([50]))
    with pytest.raises(ValueError, match=r"\[S, F\]"):
        features.foot_slip(np.zeros((100, 4, 3)), np.ones((100, 3), bool), np.array([50]))
    with pytest.raises(ValueError, match=r"\[S\]"):
        features.cost_of_transport(np.zeros((100, 12)), np.zeros((100, 12)), 30.0, np.zeros(99), np.array([50]))
    with pytest.raises(ValueError, match=r"\[K\]"):
        features.failure_labels(np.zeros((3, 2)), [1.0])
    with pytest.raises(ValueError, match=r"\[K, 4\]"):
        features.fit_zscore(np.zeros((10, 3)), np.ones(10, bool))


# ----------------------------------------------------------------------------------------------------
# Legged hooks


def test_foot_slip_on_known_inputs():
    num = 300
    vel = np.zeros((num, 4, 3))
    contacts = np.zeros((num, 4), bool)
    vel[:, 0] = (0.3, 0.4, 5.0)  # horizontal speed 0.5; the vertical 5 m/s must not count
    contacts[:, 0] = True
    contacts[::2, 1] = True  # foot 1 sticks (speed 0) on every other sample
    vel[:, 2] = np.nan  # foot 2 is in the air with garbage velocity: not read
    vel[:, 3] = (2.0, 0.0, 0.0)  # foot 3 swings fast in the air: not in contact, not counted
    contacts[150:] = False  # flight from sample 150 on
    targets, valid = features.foot_slip(vel, contacts, np.array([50, 100, 150, 190]), window=50)
    np.testing.assert_array_equal(valid, [True, True, True, False])  # 190: samples 165 ... 214, all in flight
    # Samples 25 ... 74 and 75 ... 124: 50 contacts of foot 0 at 0.5 m/s and 25 of foot 1 at 0.
    np.testing.assert_allclose(targets[:2], 0.5 * 50 / 75, rtol=1e-6)
    # Samples 125 ... 174: contact until 149, so 25 of foot 0 and 12 of foot 1 (126, 128, ..., 148).
    assert targets[2] == pytest.approx(0.5 * 25 / 37, rel=1e-6)
    assert targets.shape == (4,) and targets[3] == 0


def test_foot_slip_flight_window_is_invalid():
    vel = np.ones((100, 2, 3))
    targets, valid = features.foot_slip(vel, np.zeros((100, 2), bool), np.array([50]))
    assert not valid[0] and targets[0] == 0


def test_cost_of_transport_on_known_inputs():
    num = 200
    tau = np.tile([2.0, -3.0], (num, 1))
    qdot = np.tile([1.0, 2.0], (num, 1))  # |2 * 1| + |-3 * 2| = 8 W
    v = np.full(num, 0.5)
    targets, valid = features.cost_of_transport(tau, qdot, 10.0, v, np.array([100, 10]), window=50)
    np.testing.assert_array_equal(valid, [True, False])
    assert targets[0] == pytest.approx(8.0 / (10.0 * 9.81 * 0.5), rel=1e-6)
    # Standing still: the speed is floored at eps.
    targets, _ = features.cost_of_transport(tau, qdot, 10.0, np.zeros(num), np.array([100]), eps=0.01)
    assert targets[0] == pytest.approx(8.0 / (10.0 * 9.81 * 0.01), rel=1e-6)


def test_legged_targets_read_the_legged_channels():
    """A hand-made 65-channel legged trajectory: a 2 Hz acc_z sinusoid, 0.5 m/s, two feet in contact sliding
    at 0.2 m/s (the others in the air and fast), every joint at 10 N m x 2 rad/s."""
    from feelwm_jax.schema import ANYMAL

    lc = {name: i for i, name in enumerate(ANYMAL.proprio_channels)}
    num = 300
    x = np.zeros((num, len(lc)))
    x[:, lc["acc_z"]] = 9.81 + 2.0 * np.sin(2 * np.pi * 2.0 * t_of(num))
    x[:, lc["ground_speed"]] = 0.5
    for leg in ("LF", "RH"):
        x[:, lc[f"contact_{leg}"]] = 1.0
        x[:, lc[f"foot_vx_{leg}"]], x[:, lc[f"foot_vy_{leg}"]] = 0.12, 0.16  # 0.2 m/s
    for leg in ("RF", "LH"):
        x[:, lc[f"foot_vx_{leg}"]] = 3.0  # swinging: not slip
    for j in ANYMAL.joints:
        x[:, lc[f"tau_{j}"]], x[:, lc[f"qd_{j}"]] = 10.0, -2.0
    targets, valid = features.physical_targets(ANYMAL, x, np.array([100, 150, 10]), window=50)
    assert targets.shape == (3, 5) and list(valid) == [True, True, False]
    names = ANYMAL.targets
    np.testing.assert_allclose(targets[:2, names.index("roughness")], 2.0 / math.sqrt(2), rtol=1e-3)
    np.testing.assert_allclose(targets[:2, names.index("foot_slip")], 0.2, rtol=1e-5)
    np.testing.assert_allclose(targets[:2, names.index("cost_of_transport")], 12 * 20.0 / (44.96 * 9.81 * 0.5),
                               rtol=1e-5)
    np.testing.assert_allclose(targets[:2, names.index("slope")], 0.0, atol=1e-9)
    assert np.all(targets[2] == 0)
    # A log without foot velocities cannot supervise foot slip; without joint torques, not the CoT.
    assert features.available_targets(["foot_vx_LF"], "anymal") == (
        "roughness", "angular_instability", "slope", "cost_of_transport")
    assert "cost_of_transport" not in features.available_targets(["tau_LF_HAA"], "anymal")
    with pytest.raises(ValueError, match="65"):
        features.legged_targets(np.zeros((100, 21)), np.array([50]))


# ----------------------------------------------------------------------------------------------------
# Standardisation


def test_zscore_fit_apply_invert_and_json():
    rng = np.random.default_rng(4)
    targets = rng.normal([1.0, -2.0, 0.1, 5.0], [0.5, 2.0, 0.01, 1.0], size=(500, 4)).astype(np.float32)
    targets[:, 3] = 5.0  # a constant channel: std floored, not 0
    valid = np.ones(500, bool)
    valid[::7] = False
    targets[~valid] = 1e6  # invalid rows must not enter the statistics
    z = features.fit_zscore(targets, valid)
    assert z.names == features.TARGET_NAMES and z.mean.dtype == np.float32
    np.testing.assert_allclose(z.mean, targets[valid].mean(axis=0), rtol=1e-5)
    np.testing.assert_allclose(z.std[:3], targets[valid, :3].std(axis=0), rtol=1e-5)
    assert z.std[3] == pytest.approx(1e-6)
    scored = z.apply(targets[valid])
    np.testing.assert_allclose(scored[:, :3].mean(axis=0), 0.0, atol=1e-4)
    np.testing.assert_allclose(scored[:, :3].std(axis=0), 1.0, rtol=1e-4)
    np.testing.assert_allclose(z.invert(scored), targets[valid], rtol=1e-5, atol=1e-5)
    back = features.ZScore.from_dict(json.loads(json.dumps(z.to_dict())))
    np.testing.assert_array_equal(back.mean, z.mean)
    np.testing.assert_array_equal(back.std, z.std)
    assert back.names == z.names
    with pytest.raises(ValueError, match="valid"):
        features.fit_zscore(targets, np.zeros(500, bool))
    with pytest.raises(ValueError, match=r"\[\.\.\., 4\]"):
        z.apply(np.zeros((3, 2)))


# ----------------------------------------------------------------------------------------------------
# Failure labels


def test_failure_labels_windows_before_each_failure():
    times = np.arange(0.0, 10.01, 0.25)
    labels = features.failure_labels(times, [8.0, 5.0])  # any order
    want = ((times >= 4.0) & (times <= 5.0)) | ((times >= 7.0) & (times <= 8.0))
    np.testing.assert_array_equal(labels, want)
    assert labels[times == 4.0].all()  # exactly one interval before: unsafe
    assert not features.failure_labels(np.array([5.001, 3.999]), [5.0]).any()  # just after / just before
    np.testing.assert_array_equal(features.failure_labels(times, [5.0], interval=0.5), (times >= 4.5) & (times <= 5.0))
    assert not features.failure_labels(times, []).any()
    assert not features.failure_labels(np.array([np.nan]), [1.0]).any()


def test_failure_labels_survive_float32_failure_times():
    # The simulator records failure times in float32: float32(3.7) - 2.7 = 1.00000005 s, which must still
    # count as one interval before the failure.
    times = np.arange(100) * 0.1
    labels = features.failure_labels(times, [np.float32(3.7)])
    np.testing.assert_array_equal(np.flatnonzero(labels), np.arange(27, 38))
    labels = features.failure_labels(times.astype(np.float32), [np.float32(3.7)])
    np.testing.assert_array_equal(np.flatnonzero(labels), np.arange(27, 38))


def test_hazard_labels():
    labels = features.hazard_labels(np.array([0.1, 0.6, np.nan, 0.5]), 0.5)
    np.testing.assert_array_equal(labels, [False, True, False, False])
    assert labels.dtype == bool
