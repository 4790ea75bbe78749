"""geometry: one definition for numpy and jax.numpy callers, padded polylines, batched points."""

import jax.numpy as jnp
import numpy as np
import pytest

from feelwm_jax import geometry as geo


def test_quaternions_round_trip_in_numpy_and_jax():
    rpy = np.array([[0.1, -0.2, 2.5], [-1.0, 0.4, -3.0]])
    for xp in (np, jnp):
        q = geo.quat_from_rpy(xp.asarray(rpy), xp)
        assert q.shape == (2, 4)
        np.testing.assert_allclose(np.linalg.norm(np.asarray(q), axis=-1), 1.0, atol=1e-6)
        np.testing.assert_allclose(np.asarray(geo.rpy_from_quat(q, xp)), rpy, atol=1e-5)
    q = geo.quat_from_rpy(np.array([0.0, 0.0, np.pi / 2]))  # yaw 90 deg: body x points along world y
    np.testing.assert_allclose(geo.rotate_body_to_world(q, np.array([1.0, 0.0, 0.0])), [0, 1, 0], atol=1e-12)
    assert geo.ground_speed(q, np.array([0.3, 0.4, 2.0])) == pytest.approx(0.5)
    assert geo.up_z_from_quat(geo.quat_from_rpy(np.array([np.pi / 2, 0.0, 0.0]))) == pytest.approx(0.0, abs=1e-12)


def test_pose_change_inverts_integration():
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, np.pi / 2], [1.0, 2.0, np.pi], [0.0, 2.0, -np.pi / 2]])
    ch = geo.pose_change(poses[:-1], poses[1:])
    np.testing.assert_allclose(ch[1], [2.0, 0.0, np.pi / 2], atol=1e-12)  # facing +y, 2 m ahead, turn left
    np.testing.assert_allclose(ch[2, 2], np.pi / 2, atol=1e-12)  # pi -> -pi/2 is +pi/2, wrapped
    np.testing.assert_allclose(np.asarray(geo.pose_change(jnp.asarray(poses[:-1]), jnp.asarray(poses[1:]), jnp)),
                               ch, atol=1e-6)
    back = geo.integrate_pose_changes(poses[0], ch)
    np.testing.assert_allclose(back[:, :2], poses[:, :2], atol=1e-12)
    np.testing.assert_allclose(geo.wrap_angle(back[:, 2] - poses[:, 2]), 0.0, atol=1e-12)


def test_polyline_projection_padded_batched_and_in_jax():
    pts = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [9.0, 9.0]])  # the last point is padding when n = 3
    s, i, d = geo.project_on_polyline(pts, np.array([4.5, 1.0]), 3)
    assert (float(s), int(i), float(d)) == (pytest.approx(5.0), 1, pytest.approx(0.5))
    s_j, i_j, d_j = geo.project_on_polyline(jnp.asarray(pts), jnp.array([4.5, 1.0]), 3, jnp)
    assert float(s_j) == pytest.approx(5.0) and int(i_j) == 1 and float(d_j) == pytest.approx(0.5)
    many = np.array([[4.5, 1.0], [2.0, -1.0], [6.0, 5.0]])
    s, i, d = geo.project_on_polyline(pts[:3], many)  # unpadded, several points at once
    np.testing.assert_allclose(s, [5.0, 2.0, 7.0])
    np.testing.assert_array_equal(i, [1, 0, 1])
    np.testing.assert_allclose(d, [0.5, 1.0, np.hypot(2.0, 2.0)])
    assert geo.polyline_length(pts, 3) == pytest.approx(7.0) and geo.polyline_length(pts[:3]) == pytest.approx(7.0)
    p, heading = geo.point_at_arclength(jnp.asarray(pts), 5.5, 3, jnp)
    np.testing.assert_allclose(np.asarray(p), [4.0, 1.5], atol=1e-6)
    assert float(heading) == pytest.approx(np.pi / 2)
    p, _ = geo.point_at_arclength(pts, 100.0, 3)  # clamped to the end, padding ignored
    np.testing.assert_allclose(p, [4.0, 3.0])
