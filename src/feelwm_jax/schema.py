"""One owner for the names every stage shares: the action layout, and per robot the proprio channels of a
100 Hz sample, the failure kinds, the physical targets and the driven joints.

The simulator writes these channels, MCAP episodes store them, the importers map real logs onto them,
``features`` computes targets from them and datasets record which were present. Nothing here imports
MuJoCo, so reading a log or a dataset never does.
"""

from __future__ import annotations

from dataclasses import dataclass

# The planner's and the model's action: the body-frame pose change (dx [m], dy [m], dpsi [rad]) over dt [s].
ACTION_LABELS = ("dx", "dy", "dpsi", "dt")
ACTION_DIM = len(ACTION_LABELS)


@dataclass(frozen=True)
class RobotSchema:
    """What one robot's recordings hold, by name; ``index(name)`` gives a channel's position in a sample."""

    name: str
    proprio_channels: tuple[str, ...]
    failures: tuple[str, ...]  # the failure kinds its env reports, in the order of its failure flags
    targets: tuple[str, ...]  # the physical features the model predicts (features.py computes them)
    joints: tuple[str, ...]  # the driven joints, in /joint_states order

    def index(self, channel: str) -> int:
        try:
            return self.proprio_channels.index(channel)
        except ValueError:
            raise KeyError(f"{self.name} has no proprio channel {channel!r}; it has {', '.join(self.proprio_channels)}"
                           ) from None


HUSKY = RobotSchema(
    name="husky",
    proprio_channels=(
        "acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z", "vel_x", "vel_y", "vel_z", "roll", "pitch", "yaw",
        "wheel_vel_fl", "wheel_vel_fr", "wheel_vel_rl", "wheel_vel_rr",
        "wheel_trq_fl", "wheel_trq_fr", "wheel_trq_rl", "wheel_trq_rr", "ground_speed",
    ),  # fmt: skip
    failures=("rollover", "collision", "stall", "diverged"),
    targets=("roughness", "angular_instability", "slip", "slope"),
    joints=("wheel_fl", "wheel_fr", "wheel_rl", "wheel_rr"),
)

LEGS = ("LF", "RF", "LH", "RH")
ANYMAL_JOINTS = tuple(f"{leg}_{j}" for leg in LEGS for j in ("HAA", "HFE", "KFE"))  # the actuator order

ANYMAL = RobotSchema(
    name="anymal",
    proprio_channels=(
        "acc_x", "acc_y", "acc_z", "gyro_x", "gyro_y", "gyro_z", "vel_x", "vel_y", "vel_z", "roll", "pitch", "yaw",
        *(f"q_{j}" for j in ANYMAL_JOINTS), *(f"qd_{j}" for j in ANYMAL_JOINTS), *(f"tau_{j}" for j in ANYMAL_JOINTS),
        *(f"contact_{leg}" for leg in LEGS),  # 1 while the foot touches the ground
        # World-frame velocities of the foot spheres' lowest points (leg odometry gives them): foot slip reads them.
        *(f"foot_v{a}_{leg}" for leg in LEGS for a in "xyz"),
        "ground_speed",
    ),  # fmt: skip
    # rollover: tipped past the tilt limits; fall: the trunk sank towards the ground (a leg gave way);
    # collision: the trunk touched an obstacle.
    failures=("rollover", "fall", "collision", "stall", "diverged"),
    targets=("roughness", "angular_instability", "foot_slip", "slope", "cost_of_transport"),
    joints=ANYMAL_JOINTS,
)

ROBOTS = {r.name: r for r in (HUSKY, ANYMAL)}
# Every robot's failure kinds, in one order (reports that mix robots, or do not know which, list these).
ALL_FAILURES = tuple(dict.fromkeys(ANYMAL.failures + HUSKY.failures))


def robot_schema(name: str) -> RobotSchema:
    if name not in ROBOTS:
        raise ValueError(f"no recording schema for robot {name!r}; known: {', '.join(sorted(ROBOTS))}")
    return ROBOTS[name]


# The wheeled robot's names, which today's env, episodes and datasets use.
PROPRIO_CHANNELS = HUSKY.proprio_channels
FAILURES = HUSKY.failures
TARGET_NAMES = HUSKY.targets
WHEEL_JOINTS = HUSKY.joints
