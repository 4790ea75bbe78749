"""Camera views at given poses, without physics: the robot is placed resting on the terrain at (x, y, yaw)
and only the kinematics run (no contacts, no dynamics), then the env's batched renderer draws the views
(with its camera mount).

This is what the goal-signal benchmark and the true-view oracle planner need: the view the camera would
have at a candidate's kinematic endpoint. It is terrain-blind about what happens on the way there (like
a visual-only model) but not about where the robot stands: the body is tilted to its wheels' ground
heights, as ``RoughTerrainEnv.resting_qpos`` places it at a reset.

Warp fixes a render context's world count at creation, so a ``ViewRenderer`` renders exactly ``batch``
poses per call; ``render_many`` pads any number of poses to whole batches on the host.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from feelwm_jax.sim.env import RoughTerrainEnv


class ViewRenderer:
    """``render(poses [batch, 3]) -> (rgb [batch, H, W, 3] uint8, depth [batch, H, W] m)``, jittable."""

    def __init__(self, env: RoughTerrainEnv, batch: int):
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        self.env, self.batch = env, int(batch)
        self._rc = env.render_context(self.batch)
        self.render = jax.jit(self._render)

    def place(self, pose):
        """mjx Data of one world with the robot resting at pose (x, y, yaw): kinematics and lights (the
        cameras' poses are set by ``env.render_batch``)."""
        env = self.env
        qpos = env.resting_qpos(pose[0], pose[1], pose[2])
        return env.place(env.template_data().replace(qpos=qpos, qvel=jnp.zeros(env.mj_model.nv)))

    def _render(self, poses):
        if poses.shape != (self.batch, 3):
            raise ValueError(f"poses must be [{self.batch}, 3] (x, y, yaw), got {poses.shape}")
        data = jax.vmap(self.place)(poses.astype(jnp.float32))
        return self.env.render_batch(data, self._rc)

    def render_many(self, poses) -> tuple[np.ndarray, np.ndarray]:
        """Any number of poses [P, 3] (host): whole batches, the last one padded. numpy outputs."""
        poses = np.asarray(poses, np.float32).reshape(-1, 3)
        rgbs, depths = [], []
        for start in range(0, len(poses), self.batch):
            chunk = poses[start:start + self.batch]
            pad = np.concatenate([chunk, np.repeat(chunk[-1:], self.batch - len(chunk), 0)])
            rgb, depth = jax.device_get(self.render(jnp.asarray(pad)))
            rgbs.append(rgb[: len(chunk)])
            depths.append(depth[: len(chunk)])
        return np.concatenate(rgbs), np.concatenate(depths)
