"""The ANYmal-C-class model (``envs/robots/anymal.xml``) against ../shared/reference/LEGGED.md, in C MuJoCo on a
flat plane: masses, joint order and ranges, the standing keyframe's forward kinematics, the joint signs, and
standing for 5 s."""

import mujoco
import numpy as np
import pytest

from feelwm_jax.paths import envs_dir

LEGS = ("LF", "RF", "LH", "RH")
JOINTS = tuple(f"{leg}_{j}" for leg in LEGS for j in ("HAA", "HFE", "KFE"))
FEET = {"LF": (0.384, 0.301), "RF": (0.384, -0.301), "LH": (-0.384, 0.301), "RH": (-0.384, -0.301)}


@pytest.fixture(scope="module")
def model():
    spec = mujoco.MjSpec.from_file(str(envs_dir() / "robots" / "anymal.xml"))
    floor = spec.worldbody.add_geom()
    floor.type, floor.size, floor.contype, floor.conaffinity = mujoco.mjtGeom.mjGEOM_PLANE, [10, 10, 0.1], 1, 1
    return spec.compile()


def _feet(m, d):
    """Foot sphere centres in the trunk frame (the trunk is level in these tests)."""
    return {leg: d.geom_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{leg}_foot")] - d.xpos[1] for leg in LEGS}


def test_masses_joints_and_ranges(model):
    m = model
    assert m.body_subtreemass[1] == pytest.approx(45.0, abs=0.1)
    assert m.body_mass[1] == pytest.approx(19.2)
    names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(1, m.njnt)]
    assert tuple(names) == JOINTS and m.nu == 12  # actuators = qpos[7:19] in this order
    assert [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in range(m.nu)] == list(JOINTS)
    ranges = {n: m.jnt_range[i + 1] for i, n in enumerate(names)}
    np.testing.assert_allclose(ranges["LF_HAA"], [-0.72, 0.49], atol=1e-3)
    np.testing.assert_allclose(ranges["RH_HAA"], [-0.49, 0.72], atol=1e-3)
    np.testing.assert_allclose(ranges["LF_KFE"], [-9.42, 9.42], atol=1e-2)
    assert np.all(m.actuator_forcerange[:, 1] == 80) and np.all(m.actuator_gainprm[:, 0] == 150)
    # Only the feet stand on the ground (contype bit 1); the trunk's boxes (bit 2) touch obstacles only.
    ground = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)
              if m.geom_contype[g] & 1 and m.geom_bodyid[g] != 0]
    assert sorted(ground) == sorted(f"{leg}_foot" for leg in LEGS)
    obstacle_only = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom)
                     if m.geom_contype[g] == 2]
    assert sorted(obstacle_only) == ["trunk", "trunk_front", "trunk_rear"]
    assert all(m.geom_conaffinity[g] == 0 for g in range(m.ngeom) if m.geom_contype[g] == 2)


def test_keyframe_forward_kinematics_and_joint_signs(model):
    m = model
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    for leg, (x, y) in FEET.items():
        np.testing.assert_allclose(_feet(m, d)[leg], [x, y, -0.529], atol=0.01)
        foot = d.geom_xpos[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{leg}_foot")]
        assert abs(foot[2] - 0.03) < 0.005  # sphere bottoms just touch the ground
    stand = _feet(m, d)

    def feet_after(joint, delta):
        d.qpos[:] = m.key_qpos[0]
        d.qpos[7 + JOINTS.index(joint)] += delta
        mujoco.mj_forward(m, d)
        return _feet(m, d)

    # Knees flex with negative KFE in front, positive behind ("X" stance): flexing lifts the foot.
    assert feet_after("LF_KFE", -0.2)["LF"][2] > stand["LF"][2] + 0.01
    assert feet_after("RH_KFE", +0.2)["RH"][2] > stand["RH"][2] + 0.01
    # Positive HAA moves a foot to +y on every leg (outward on the left, inward on the right).
    assert feet_after("LF_HAA", 0.2)["LF"][1] > stand["LF"][1] + 0.05
    assert feet_after("RF_HAA", 0.2)["RF"][1] > stand["RF"][1] + 0.05
    # Positive HFE swings a foot backward on every leg.
    assert feet_after("LH_HFE", 0.2)["LH"][0] < stand["LH"][0] - 0.05


def _stand(m, feedforward: bool, seconds: float = 5.0):
    """Hold the keyframe with the position servos, with or without the static gravity feed-forward (each servo's
    target offset by tau / kp, tau = gravity bias - J^T (m g / 4) at each foot)."""
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_forward(m, d)
    tau = d.qfrc_bias.copy()
    for leg in LEGS:
        jac = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jac, None, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{leg}_foot"))
        tau -= jac.T @ np.array([0.0, 0.0, m.body_subtreemass[1] * -m.opt.gravity[2] / 4])
    d.ctrl[:] = m.key_ctrl[0] + (tau[6:] / m.actuator_gainprm[:, 0] if feedforward else 0.0)
    for _ in range(int(seconds / m.opt.timestep)):
        mujoco.mj_step(m, d)
    return d


def test_standing_holds_the_keyframe_with_gravity_feedforward(model):
    d = _stand(model, feedforward=True)
    assert abs(d.qpos[2] - 0.56) < 0.02  # within 2 cm of the keyframe's trunk height after 5 s
    assert np.hypot(*d.qpos[:2]) < 0.05  # no drift
    assert d.qpos[3] > 0.999  # level
    np.testing.assert_allclose(d.qpos[7:], model.key_qpos[0][7:], atol=0.01)
    # The servos alone (kp 150) sag 9 cm below it: the tracker must add the feed-forward.
    assert _stand(model, feedforward=False).qpos[2] < 0.56 - 0.05
