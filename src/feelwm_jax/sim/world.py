"""Compose one MuJoCo model: the shared terrain (hfield + painted texture + obstacle geoms) and a robot.

The robot MJCF (``envs/robots/ROBOT.xml``) is included as-is; heights and texture pixels are written
into the compiled model, so the XML stays small and the arrays come straight from ``sim.terrain``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np

from feelwm_jax.paths import envs_dir
from feelwm_jax.sim import routes as routes_mod
from feelwm_jax.sim import scenery as scenery_mod
from feelwm_jax.sim import terrain as terrain_mod

ROBOTS = ("husky", "anymal")
TIMESTEP = 0.01  # s: one physics step per 100 Hz sensor sample


@dataclass(frozen=True)
class World:
    model: mujoco.MjModel
    terrain: terrain_mod.Terrain
    routes: dict[str, routes_mod.Route]
    robot: str
    seed: int
    ids: dict[str, int]  # named ids: sensor addresses, geoms, bodies

    @property
    def xml(self) -> str:
        return self._xml  # type: ignore[attr-defined]


def with_routes(world: World, *routes) -> World:
    """The same world with extra routes (e.g. ``routes.section``s) that envs can start on and end at."""
    out = dataclasses.replace(world, routes={**world.routes, **{r.name: r for r in routes}})
    object.__setattr__(out, "_xml", world.xml)
    return out


def _obstacle_xml(i: int, g: terrain_mod.Obstacle) -> str:
    size = " ".join(f"{v:.4f}" for v in g.size)
    pos = " ".join(f"{v:.4f}" for v in g.pos)
    euler = " ".join(f"{v:.3f}" for v in g.euler)
    rgba = " ".join(f"{v:.3f}" for v in g.rgba)
    # conaffinity 3: touched by wheels (bit 1) and by the chassis (bit 2, which is what counts as collision).
    return (f'<geom name="obstacle_{i}" type="{g.kind}" size="{size}" pos="{pos}" euler="{euler}" rgba="{rgba}" '
            f'contype="1" conaffinity="3" friction="0.9 0.02 0.001"/>')


def _fmt(v) -> str:
    return " ".join(f"{a:.4g}" for a in v)


def _visual_xml(i: int, g: scenery_mod.VisualGeom) -> str:
    mat = f' material="{g.material}"' if g.material else ""
    # contype/conaffinity 0: no collision pairs at all, so physics and contact counts are unchanged.
    return (f'<geom name="scenery_{i}" type="{g.kind}" size="{_fmt(g.size)}" pos="{_fmt(g.pos)}" '
            f'euler="{_fmt(g.euler)}" rgba="{_fmt(g.rgba)}"{mat} contype="0" conaffinity="0" '
            f'group="{scenery_mod.GROUP}" mass="0"/>')


def _assets_xml(terrain: terrain_mod.Terrain) -> str:
    """Skybox (its pixels are written after compiling) and the scenery's speckle materials."""
    out = []
    if terrain.sky is not None:
        w = terrain.sky.shape[1]
        out.append(f'<texture name="sky" type="skybox" builtin="flat" rgb1="0.5 0.6 0.8" width="{w}" height="{w}"/>')
    if terrain.scenery:
        for name, t in scenery_mod.MATERIALS.items():
            out.append(f'<texture name="{name}" type="2d" builtin="flat" rgb1="{_fmt(t["rgb1"])}" mark="random" '
                       f'random="{t["random"]}" markrgb="{_fmt(t["markrgb"])}" width="32" height="32"/>')
            out.append(f'<material name="{name}" texture="{name}" texrepeat="2 2" specular="0" shininess="0"/>')
    return "\n    ".join(out)


def world_xml(terrain: terrain_mod.Terrain, robot: str) -> str:
    ny, nx = terrain.shape
    x0, x1, y0, y1 = terrain.extent
    zmin, zmax = float(terrain.heights.min()), float(terrain.heights.max())
    zrange = max(zmax - zmin, 1e-3)
    ty, tx = terrain.texture.shape[:2]
    obstacles = "\n    ".join(_obstacle_xml(i, g) for i, g in enumerate(terrain.obstacles))
    visual = "\n    ".join(_visual_xml(i, g) for i, g in enumerate(terrain.scenery))
    return f"""<mujoco model="{terrain.name}_{robot}">
  <compiler angle="degree"/>
  <!-- implicitfast: the wheel velocity servos are stiff for an explicit step at 100 Hz. -->
  <option timestep="{TIMESTEP}" integrator="implicitfast"/>
  <visual>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
    <map zfar="60"/>
  </visual>
  <include file="robot.xml"/>
  <asset>
    <hfield name="terrain" nrow="{ny}" ncol="{nx}" size="{(x1 - x0) / 2:.4f} {(y1 - y0) / 2:.4f} {zrange:.4f} 1.0"/>
    <texture name="terrain" type="2d" width="{tx}" height="{ty}" builtin="flat" rgb1="0.3 0.45 0.2"/>
    <material name="terrain" texture="terrain" texrepeat="1 1" specular="0" shininess="0"/>
    {_assets_xml(terrain)}
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 20" dir="0.35 0.45 -0.82" diffuse="0.55 0.55 0.52"
           ambient="0.2 0.2 0.22" castshadow="false"/>
    <geom name="terrain" type="hfield" hfield="terrain" material="terrain"
          pos="{(x0 + x1) / 2:.4f} {(y0 + y1) / 2:.4f} {zmin:.4f}"
          contype="1" conaffinity="5" friction="1.2 0.02 0.001"/>
    {obstacles}
    {visual}
  </worldbody>
</mujoco>
"""


def _sensor_adr(model: mujoco.MjModel, name: str) -> int:
    return int(model.sensor_adr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)])


@lru_cache(maxsize=4)
def build_world(world: str = "offroad", seed: int = 0, robot: str = "husky") -> World:
    """The compiled model of a world map with one robot. Cached: tests and the CLI share it."""
    if robot not in ROBOTS:
        raise ValueError(f"unknown robot {robot!r}; valid: {', '.join(ROBOTS)}")
    spec, _ = terrain_mod.load_world_spec(world)
    terrain = terrain_mod.generate(spec, seed)
    routes = {r.name: r for r in routes_mod.routes_in_world(spec["name"])}
    return compile_world(terrain, routes, robot, seed)


def compile_world(terrain: terrain_mod.Terrain, routes: dict, robot: str = "husky", seed: int = 0) -> World:
    """Compile a generated terrain (heights, texture, obstacles, scenery, sky) with a robot."""
    robot_xml = (envs_dir() / "robots" / f"{robot}.xml").read_bytes()
    xml = world_xml(terrain, robot)
    model = mujoco.MjModel.from_xml_string(xml, assets={"robot.xml": robot_xml})
    zmin, zmax = float(terrain.heights.min()), float(terrain.heights.max())
    model.hfield_data[:] = ((terrain.heights - zmin) / max(zmax - zmin, 1e-3)).ravel()
    tex_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, "terrain")
    adr = int(model.tex_adr[tex_id])
    # MuJoCo's 2-D texture row 0 maps to the hfield's maximum y (checked by rendering top-down in tests).
    texture = np.ascontiguousarray(terrain.texture[::-1])
    model.tex_data[adr:adr + texture.size] = texture.ravel()
    if terrain.sky is not None:
        sky_adr = int(model.tex_adr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TEXTURE, "sky")])
        model.tex_data[sky_adr:sky_adr + terrain.sky.size] = terrain.sky.ravel()
    ids = {"base_body": mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "base"),
           "camera": mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "front")}
    for name in ("imu_acc", "imu_gyro", "imu_vel", "base_quat", "base_pos"):
        ids[name] = _sensor_adr(model, name)
    if robot == "husky":
        ids["chassis_geom"] = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "chassis")
        ids["chassis_contact"] = _sensor_adr(model, "chassis_contact")
        for w in ("fl", "fr", "rl", "rr"):
            ids[f"wheel_{w}_vel"] = _sensor_adr(model, f"wheel_{w}_vel")
            ids[f"wheel_{w}_trq"] = _sensor_adr(model, f"wheel_{w}_trq")
    else:  # anymal: each joint sensor block (pos, vel, trq) is written in actuator order from LF_HAA
        ids["chassis_geom"] = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "trunk")
        ids["chassis_contact"] = _sensor_adr(model, "trunk_contact")
        for kind in ("pos", "vel", "trq"):
            ids[f"joint_{kind}"] = _sensor_adr(model, f"LF_HAA_{kind}")
        for leg in ("LF", "RF", "LH", "RH"):
            ids[f"{leg}_touch"] = _sensor_adr(model, f"{leg}_touch")
            ids[f"{leg}_foot_vel"] = _sensor_adr(model, f"{leg}_foot_vel")
            ids[f"{leg}_foot_angvel"] = _sensor_adr(model, f"{leg}_foot_angvel")
    out = World(model, terrain, dict(routes), robot, seed, ids)
    object.__setattr__(out, "_xml", xml)
    return out
