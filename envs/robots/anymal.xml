<!-- ANYmal-C-class quadruped, written from ../shared/reference/LEGGED.md (the menagerie MJX variant's masses,
     joint chain and options; our own frames). ~45 kg; trunk 19.2 kg; per leg hip 2.781, thigh 3.071,
     shank 0.588 kg; foot spheres r 0.03.
     Frames: every leg body is aligned with the trunk (x forward, y left, z up). HAA turns about +x, HFE and KFE
     about +y, for all four legs; the standing keyframe (front HFE +0.5236 / KFE -0.7854, hind -0.5236 /
     +0.7854: the "X" stance) puts the foot centres at (+-0.384, +-0.301, -0.529) in the trunk frame.
     HAA ranges: left legs [-0.72, 0.49] rad, right legs [-0.49, 0.72] rad (positive moves a foot to +y); HFE
     and KFE +-9.42 rad. Angles in this file are in degrees (MJCF's default, as the world's other files), qpos
     and ctrl in radians.
     Collision: the feet (contype 1, conaffinity 1) stand on the terrain and obstacles; the trunk's boxes
     (contype 2) touch only obstacles (a collision); hips, thighs and shanks are visual. Falls are detected from
     orientation and height. -->
<mujoco>
  <default>
    <default class="anymal">
      <joint damping="1" armature="0.06"/>
      <geom contype="0" conaffinity="0" group="1" rgba="0.75 0.75 0.78 1" mass="0"/>
      <default class="anymal_foot">
        <geom type="sphere" size="0.03" contype="1" conaffinity="1" condim="3" priority="1" group="3"
              friction="0.8 0.02 0.01" solimp="0.015 1 0.031" solref="0.02 1" rgba="0.1 0.1 0.1 1"/>
      </default>
      <default class="anymal_haa">
        <joint axis="1 0 0"/>
      </default>
      <default class="anymal_pitch">
        <joint axis="0 1 0" range="-540 540"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="base" pos="0 0 0.56" childclass="anymal">
      <freejoint name="root"/>
      <inertial pos="0.0025 0 0.0502" mass="19.2" diaginertia="0.217 0.640 0.624"/>
      <!-- The trunk's boxes touch obstacles (contype 2: the world's rocks and trunks have conaffinity 3) but not
           the terrain (conaffinity 5), as the Husky's chassis: any trunk contact is a collision. -->
      <geom name="trunk" type="box" size="0.29 0.07 0.09" pos="0 0 0.03" rgba="0.85 0.35 0.1 1" contype="2"/>
      <geom name="trunk_front" type="box" size="0.06 0.12 0.07" pos="0.35 0 0.04" rgba="0.2 0.2 0.22 1"
            contype="2"/>
      <geom name="trunk_rear" type="box" size="0.06 0.12 0.07" pos="-0.35 0 0.04" rgba="0.2 0.2 0.22 1"
            contype="2"/>
      <site name="imu" pos="0 0 0.05" size="0.02"/>
      <!-- The front camera at the trunk's nose, tilted 15 deg down (like the Husky's: the ground 1-10 m ahead). -->
      <camera name="front" pos="0.42 0 0.08" xyaxes="0 -1 0 0.26 0 0.97" fovy="75"/>

      <body name="LF_HIP" pos="0.2999 0.104 0">
        <inertial pos="0.04 0.04 0" mass="2.781" diaginertia="0.0036 0.0047 0.0043"/>
        <joint name="LF_HAA" class="anymal_haa" range="-41.25 28.07"/>
        <geom type="cylinder" size="0.045 0.04" pos="0.0599 0.06 0" euler="90 0 0"/>
        <body name="LF_THIGH" pos="0.0599 0.0838 0">
          <inertial pos="0 0.05 -0.14" mass="3.071" diaginertia="0.0265 0.0259 0.0036"/>
          <joint name="LF_HFE" class="anymal_pitch"/>
          <geom type="capsule" size="0.035" fromto="0 0.06 0 0 0.1003 -0.285"/>
          <body name="LF_SHANK" pos="0 0.1003 -0.285">
            <inertial pos="0.04 0.01 -0.16" mass="0.588" diaginertia="0.0061 0.0062 0.0004"/>
            <joint name="LF_KFE" class="anymal_pitch"/>
            <geom type="capsule" size="0.025" fromto="0 0 0 0.08795 0.01305 -0.31547"/>
            <geom name="LF_foot" class="anymal_foot" pos="0.08795 0.01305 -0.31547"/>
            <site name="LF_foot" pos="0.08795 0.01305 -0.31547" size="0.031"/>
          </body>
        </body>
      </body>

      <body name="RF_HIP" pos="0.2999 -0.104 0">
        <inertial pos="0.04 -0.04 0" mass="2.781" diaginertia="0.0036 0.0047 0.0043"/>
        <joint name="RF_HAA" class="anymal_haa" range="-28.07 41.25"/>
        <geom type="cylinder" size="0.045 0.04" pos="0.0599 -0.06 0" euler="90 0 0"/>
        <body name="RF_THIGH" pos="0.0599 -0.0838 0">
          <inertial pos="0 -0.05 -0.14" mass="3.071" diaginertia="0.0265 0.0259 0.0036"/>
          <joint name="RF_HFE" class="anymal_pitch"/>
          <geom type="capsule" size="0.035" fromto="0 -0.06 0 0 -0.1003 -0.285"/>
          <body name="RF_SHANK" pos="0 -0.1003 -0.285">
            <inertial pos="0.04 -0.01 -0.16" mass="0.588" diaginertia="0.0061 0.0062 0.0004"/>
            <joint name="RF_KFE" class="anymal_pitch"/>
            <geom type="capsule" size="0.025" fromto="0 0 0 0.08795 -0.01305 -0.31547"/>
            <geom name="RF_foot" class="anymal_foot" pos="0.08795 -0.01305 -0.31547"/>
            <site name="RF_foot" pos="0.08795 -0.01305 -0.31547" size="0.031"/>
          </body>
        </body>
      </body>

      <body name="LH_HIP" pos="-0.2999 0.104 0">
        <inertial pos="-0.04 0.04 0" mass="2.781" diaginertia="0.0036 0.0047 0.0043"/>
        <joint name="LH_HAA" class="anymal_haa" range="-41.25 28.07"/>
        <geom type="cylinder" size="0.045 0.04" pos="-0.0599 0.06 0" euler="90 0 0"/>
        <body name="LH_THIGH" pos="-0.0599 0.0838 0">
          <inertial pos="0 0.05 -0.14" mass="3.071" diaginertia="0.0265 0.0259 0.0036"/>
          <joint name="LH_HFE" class="anymal_pitch"/>
          <geom type="capsule" size="0.035" fromto="0 0.06 0 0 0.1003 -0.285"/>
          <body name="LH_SHANK" pos="0 0.1003 -0.285">
            <inertial pos="-0.04 0.01 -0.16" mass="0.588" diaginertia="0.0061 0.0062 0.0004"/>
            <joint name="LH_KFE" class="anymal_pitch"/>
            <geom type="capsule" size="0.025" fromto="0 0 0 -0.08795 0.01305 -0.31547"/>
            <geom name="LH_foot" class="anymal_foot" pos="-0.08795 0.01305 -0.31547"/>
            <site name="LH_foot" pos="-0.08795 0.01305 -0.31547" size="0.031"/>
          </body>
        </body>
      </body>

      <body name="RH_HIP" pos="-0.2999 -0.104 0">
        <inertial pos="-0.04 -0.04 0" mass="2.781" diaginertia="0.0036 0.0047 0.0043"/>
        <joint name="RH_HAA" class="anymal_haa" range="-28.07 41.25"/>
        <geom type="cylinder" size="0.045 0.04" pos="-0.0599 -0.06 0" euler="90 0 0"/>
        <body name="RH_THIGH" pos="-0.0599 -0.0838 0">
          <inertial pos="0 -0.05 -0.14" mass="3.071" diaginertia="0.0265 0.0259 0.0036"/>
          <joint name="RH_HFE" class="anymal_pitch"/>
          <geom type="capsule" size="0.035" fromto="0 -0.06 0 0 -0.1003 -0.285"/>
          <body name="RH_SHANK" pos="0 -0.1003 -0.285">
            <inertial pos="-0.04 -0.01 -0.16" mass="0.588" diaginertia="0.0061 0.0062 0.0004"/>
            <joint name="RH_KFE" class="anymal_pitch"/>
            <geom type="capsule" size="0.025" fromto="0 0 0 -0.08795 -0.01305 -0.31547"/>
            <geom name="RH_foot" class="anymal_foot" pos="-0.08795 -0.01305 -0.31547"/>
            <site name="RH_foot" pos="-0.08795 -0.01305 -0.31547" size="0.031"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <!-- Position servos with the ANYdrive's +-80 N m: kp 150, kv 4 (LEGGED.md's PD range for a model-based
         tracker; newton's example uses 150 / 5). The menagerie's kp 100 with joint damping 1 lagged the trot's
         swing so far that a 0.5 m/s command walked at 0.2 m/s and fell within 6 s (sim/locomotion.py). -->
    <position name="LF_HAA" joint="LF_HAA" kp="150" kv="4" forcerange="-80 80" ctrlrange="-0.72 0.49"/>
    <position name="LF_HFE" joint="LF_HFE" kp="150" kv="4" forcerange="-80 80" ctrlrange="-9.42 9.42"/>
    <position name="LF_KFE" joint="LF_KFE" kp="150" kv="4" forcerange="-80 80" ctrlrange="-9.42 9.42"/>
    <position name="RF_HAA" joint="RF_HAA" kp="150" kv="4" forcerange="-80 80" ctrlrange="-0.49 0.72"/>
    <position name="RF_HFE" joint="RF_HFE" kp="150" kv="4" forcerange="-80 80" ctrlrange="-9.42 9.42"/>
    <position name="RF_KFE" joint="RF_KFE" kp="150" kv="4" forcerange="-80 80" ctrlrange="-9.42 9.42"/>
    <position name="LH_HAA" joint="LH_HAA" kp="150" kv="4" forcerange="-80 80" ctrlrange="-0.72 0.49"/>
    <position name="LH_HFE" joint="LH_HFE" kp="150" kv="4" forcerange="-80 80" ctrlrange="-9.42 9.42"/>
    <position name="LH_KFE" joint="LH_KFE" kp="150" kv="4" forcerange="-80 80" ctrlrange="-9.42 9.42"/>
    <position name="RH_HAA" joint="RH_HAA" kp="150" kv="4" forcerange="-80 80" ctrlrange="-0.49 0.72"/>
    <position name="RH_HFE" joint="RH_HFE" kp="150" kv="4" forcerange="-80 80" ctrlrange="-9.42 9.42"/>
    <position name="RH_KFE" joint="RH_KFE" kp="150" kv="4" forcerange="-80 80" ctrlrange="-9.42 9.42"/>
  </actuator>
  <sensor>
    <accelerometer name="imu_acc" site="imu"/>
    <gyro name="imu_gyro" site="imu"/>
    <velocimeter name="imu_vel" site="imu"/>
    <framequat name="base_quat" objtype="site" objname="imu"/>
    <framepos name="base_pos" objtype="site" objname="imu"/>
    <touch name="LF_touch" site="LF_foot"/>
    <touch name="RF_touch" site="RF_foot"/>
    <touch name="LH_touch" site="LH_foot"/>
    <touch name="RH_touch" site="RH_foot"/>
    <!-- Foot-centre velocities in the world frame (foot slip) and trunk contact (collision). -->
    <framelinvel name="LF_foot_vel" objtype="site" objname="LF_foot"/>
    <framelinvel name="RF_foot_vel" objtype="site" objname="RF_foot"/>
    <framelinvel name="LH_foot_vel" objtype="site" objname="LH_foot"/>
    <framelinvel name="RH_foot_vel" objtype="site" objname="RH_foot"/>
    <!-- The shanks' angular velocities: a rolling foot's centre moves while its contact point stays. -->
    <frameangvel name="LF_foot_angvel" objtype="site" objname="LF_foot"/>
    <frameangvel name="RF_foot_angvel" objtype="site" objname="RF_foot"/>
    <frameangvel name="LH_foot_angvel" objtype="site" objname="LH_foot"/>
    <frameangvel name="RH_foot_angvel" objtype="site" objname="RH_foot"/>
    <contact name="trunk_contact" body1="base" num="1" data="found"/>
    <!-- Joint positions, velocities and torques (the /joint_states of a legged episode), actuator order. -->
    <jointpos name="LF_HAA_pos" joint="LF_HAA"/>
    <jointpos name="LF_HFE_pos" joint="LF_HFE"/>
    <jointpos name="LF_KFE_pos" joint="LF_KFE"/>
    <jointpos name="RF_HAA_pos" joint="RF_HAA"/>
    <jointpos name="RF_HFE_pos" joint="RF_HFE"/>
    <jointpos name="RF_KFE_pos" joint="RF_KFE"/>
    <jointpos name="LH_HAA_pos" joint="LH_HAA"/>
    <jointpos name="LH_HFE_pos" joint="LH_HFE"/>
    <jointpos name="LH_KFE_pos" joint="LH_KFE"/>
    <jointpos name="RH_HAA_pos" joint="RH_HAA"/>
    <jointpos name="RH_HFE_pos" joint="RH_HFE"/>
    <jointpos name="RH_KFE_pos" joint="RH_KFE"/>
    <jointvel name="LF_HAA_vel" joint="LF_HAA"/>
    <jointvel name="LF_HFE_vel" joint="LF_HFE"/>
    <jointvel name="LF_KFE_vel" joint="LF_KFE"/>
    <jointvel name="RF_HAA_vel" joint="RF_HAA"/>
    <jointvel name="RF_HFE_vel" joint="RF_HFE"/>
    <jointvel name="RF_KFE_vel" joint="RF_KFE"/>
    <jointvel name="LH_HAA_vel" joint="LH_HAA"/>
    <jointvel name="LH_HFE_vel" joint="LH_HFE"/>
    <jointvel name="LH_KFE_vel" joint="LH_KFE"/>
    <jointvel name="RH_HAA_vel" joint="RH_HAA"/>
    <jointvel name="RH_HFE_vel" joint="RH_HFE"/>
    <jointvel name="RH_KFE_vel" joint="RH_KFE"/>
    <actuatorfrc name="LF_HAA_trq" actuator="LF_HAA"/>
    <actuatorfrc name="LF_HFE_trq" actuator="LF_HFE"/>
    <actuatorfrc name="LF_KFE_trq" actuator="LF_KFE"/>
    <actuatorfrc name="RF_HAA_trq" actuator="RF_HAA"/>
    <actuatorfrc name="RF_HFE_trq" actuator="RF_HFE"/>
    <actuatorfrc name="RF_KFE_trq" actuator="RF_KFE"/>
    <actuatorfrc name="LH_HAA_trq" actuator="LH_HAA"/>
    <actuatorfrc name="LH_HFE_trq" actuator="LH_HFE"/>
    <actuatorfrc name="LH_KFE_trq" actuator="LH_KFE"/>
    <actuatorfrc name="RH_HAA_trq" actuator="RH_HAA"/>
    <actuatorfrc name="RH_HFE_trq" actuator="RH_HFE"/>
    <actuatorfrc name="RH_KFE_trq" actuator="RH_KFE"/>
  </sensor>
  <keyframe>
    <key name="stand" qpos="0 0 0.56 1 0 0 0  0 0.5236 -0.7854  0 0.5236 -0.7854  0 -0.5236 0.7854  0 -0.5236 0.7854"
         ctrl="0 0.5236 -0.7854  0 0.5236 -0.7854  0 -0.5236 0.7854  0 -0.5236 0.7854"/>
  </keyframe>
</mujoco>
