<!-- Clearpath-Husky-class skid-steer: 990 x 670 x 390 mm overall, ~50 kg, four 0.165 m wheels.
     Included into a world by feelwm_jax.sim.world, which supplies the terrain and obstacles.
     Collision bits: terrain and wheels use bit 1; the chassis box (contype 2) touches only obstacles
     (conaffinity 3), so any chassis contact is a collision and the box never rests on the hfield;
     the bumper capsules (contype 4) touch only the terrain (conaffinity 5).
     Wheels are spheres: MJX-JAX has no hfield-cylinder collision; the cylinders are visual only. -->
<mujoco>
  <default>
    <default class="husky_wheel">
      <geom type="sphere" size="0.165" contype="1" conaffinity="1" friction="1.0 0.02 0.001"
            condim="3" mass="2.5" rgba="0.1 0.1 0.1 1" group="3" solref="0.04 1"/>
      <!-- armature: the gearbox-reflected rotor inertia; it also keeps the stiff velocity servo stable. -->
      <joint type="hinge" axis="0 1 0" damping="0.05" armature="0.3"/>
    </default>
    <default class="husky_suspension">
      <!-- Tyre and mount compliance (~2 cm sag under load): a rigid four-wheeled body on uneven ground
           otherwise stands on three wheels and cannot skid-steer. -->
      <joint type="slide" axis="0 0 1" stiffness="6500" damping="250" range="-0.06 0.06" limited="true"/>
    </default>
    <default class="husky_wheel_visual">
      <geom type="cylinder" size="0.165 0.055" euler="90 0 0" contype="0" conaffinity="0" mass="0"
            rgba="0.12 0.12 0.12 1" group="1"/>
    </default>
  </default>
  <worldbody>
    <body name="base" pos="0 0 0.2">
      <freejoint name="root"/>
      <!-- The chassis: mass and inertia of the whole body; a box for obstacle contact. -->
      <geom name="chassis" type="box" size="0.40 0.225 0.115" pos="0 0 0.1" mass="30"
            contype="2" conaffinity="0" rgba="0.95 0.75 0.1 1" group="0"/>
      <!-- Bumpers (bit 4) touch only the terrain: nosing into a ditch wall stops against them instead of
           vaulting over the front wheels. Obstacles ignore them and meet the chassis box behind. -->
      <geom name="bumper_front" type="capsule" size="0.05 0.26" pos="0.445 0 0.06" euler="90 0 0" mass="0.5"
            contype="4" conaffinity="0" rgba="0.1 0.1 0.1 1" group="1"/>
      <geom name="bumper_rear" type="capsule" size="0.05 0.26" pos="-0.445 0 0.06" euler="90 0 0" mass="0.5"
            contype="4" conaffinity="0" rgba="0.1 0.1 0.1 1" group="1"/>
      <geom name="top_plate" type="box" size="0.30 0.20 0.01" pos="0 0 0.225" mass="0.5"
            contype="0" conaffinity="0" rgba="0.15 0.15 0.15 1" group="1"/>
      <!-- Sensor payload and computer (a typical research Husky carries ~12 kg on top): it raises the
           centre of mass to ~0.30 m, so the static tip-over angle is ~43 deg, below the slide angle. -->
      <geom name="payload" type="box" size="0.18 0.15 0.08" pos="-0.05 0 0.32" mass="12"
            contype="0" conaffinity="0" rgba="0.2 0.2 0.22 1" group="1"/>
      <site name="imu" pos="0 0 0.1" size="0.02"/>
      <camera name="front" pos="0.42 0 0.22" xyaxes="0 -1 0 0.26 0 0.97" fovy="75"/>
      <body name="wheel_fl" pos="0.256 0.2775 0">
        <joint name="susp_fl" class="husky_suspension"/>
        <joint name="wheel_fl" class="husky_wheel"/>
        <geom class="husky_wheel"/>
        <geom class="husky_wheel_visual"/>
      </body>
      <body name="wheel_fr" pos="0.256 -0.2775 0">
        <joint name="susp_fr" class="husky_suspension"/>
        <joint name="wheel_fr" class="husky_wheel"/>
        <geom class="husky_wheel"/>
        <geom class="husky_wheel_visual"/>
      </body>
      <body name="wheel_rl" pos="-0.256 0.2775 0">
        <joint name="susp_rl" class="husky_suspension"/>
        <joint name="wheel_rl" class="husky_wheel"/>
        <geom class="husky_wheel"/>
        <geom class="husky_wheel_visual"/>
      </body>
      <body name="wheel_rr" pos="-0.256 -0.2775 0">
        <joint name="susp_rr" class="husky_suspension"/>
        <joint name="wheel_rr" class="husky_wheel"/>
        <geom class="husky_wheel"/>
        <geom class="husky_wheel_visual"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <!-- Wheel velocity servos with a torque limit: the limit is what makes a ditch wall a stall. -->
    <velocity name="wheel_fl" joint="wheel_fl" kv="30" forcerange="-35 35" ctrlrange="-8 8"/>
    <velocity name="wheel_fr" joint="wheel_fr" kv="30" forcerange="-35 35" ctrlrange="-8 8"/>
    <velocity name="wheel_rl" joint="wheel_rl" kv="30" forcerange="-35 35" ctrlrange="-8 8"/>
    <velocity name="wheel_rr" joint="wheel_rr" kv="30" forcerange="-35 35" ctrlrange="-8 8"/>
  </actuator>
  <sensor>
    <accelerometer name="imu_acc" site="imu"/>
    <gyro name="imu_gyro" site="imu"/>
    <velocimeter name="imu_vel" site="imu"/>
    <framequat name="base_quat" objtype="site" objname="imu"/>
    <framepos name="base_pos" objtype="site" objname="imu"/>
    <jointvel name="wheel_fl_vel" joint="wheel_fl"/>
    <jointvel name="wheel_fr_vel" joint="wheel_fr"/>
    <jointvel name="wheel_rl_vel" joint="wheel_rl"/>
    <jointvel name="wheel_rr_vel" joint="wheel_rr"/>
    <actuatorfrc name="wheel_fl_trq" actuator="wheel_fl"/>
    <actuatorfrc name="wheel_fr_trq" actuator="wheel_fr"/>
    <actuatorfrc name="wheel_rl_trq" actuator="wheel_rl"/>
    <actuatorfrc name="wheel_rr_trq" actuator="wheel_rr"/>
    <contact name="chassis_contact" geom1="chassis" num="1" data="found"/>
  </sensor>
</mujoco>
