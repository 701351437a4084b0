<!--
  mjx_biped humanoid: 13 rigid blocks at 1 g/cm^3 (1000 kg/m^3), total 57.345 kg,
  after Angeles-Garcia et al., Frontiers in Neurorobotics 2022 (DESIGN.md 2.1).

  World frame: Z up, X forward, Y left.  Sagittal plane X-Z, frontal plane Y-Z.
  16 moving hinge joints (position actuators); waist and neck pitch/roll are the
  paper's rigid "model-completing" DOF: they keep a slot in every 20-vector
  (mjx_biped/model.py) but are welded here, so they have no joint.

  Sign conventions (both sides mirrored): positive hip/shoulder pitch swings the
  limb forward, positive hip/shoulder/ankle roll opens the limb outward, positive
  knee flexes the shank backward, positive elbow flexes the forearm forward,
  positive ankle pitch lifts the toes.

  Foot pressure sensors: touch sensors on 4 corner sites per foot, in the order
  s1 front-left, s2 front-right, s3 rear-right, s4 rear-left (seen from above).
  Each corner carries a small contact sphere; only these spheres touch the floor.

  Joint ranges are for display only (limited="false" everywhere): the paper does
  not enforce limits during training.
-->
<mujoco model="mjx_biped">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004" integrator="Euler" solver="Newton" iterations="4" ls_iterations="8">
    <flag eulerdamp="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" density="1000" rgba="0.75 0.72 0.68 1"/>
    <joint type="hinge" damping="10" armature="0.05" limited="false"/>
    <!-- kp 3000: at 1000 the body's side-to-side stiffness on one ankle (kp - m g h ~ 240 Nm/rad)
         lets an opening hip roll tilt the body and roll the loaded foot instead of lifting it, and
         no leg raise completes; 3000 keeps explicit Euler at 4 ms stable (8000 diverges). -->
    <position kp="3000" ctrllimited="false"/>
    <site group="3" rgba="1 0.3 0.3 0.4"/>
    <default class="pad">
      <geom type="sphere" size="0.005" density="0" contype="0" conaffinity="1"
            condim="3" friction="1 0.005 0.0001" rgba="0.2 0.2 0.2 1"/>
    </default>
    <default class="sensor_site">
      <site type="box" size="0.012 0.012 0.012"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256"
             rgb1="0.32 0.36 0.40" rgb2="0.24 0.27 0.30"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>

  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="5 5 0.1" material="grid" contype="1" conaffinity="0"/>

    <body name="hip" pos="0 0 0.97">
      <freejoint name="root"/>
      <geom name="hip" type="box" size="0.15 0.10 0.05"/>

      <body name="torso" pos="0 0 0.05">
        <geom name="torso" type="box" pos="0 0 0.15" size="0.15 0.10 0.15"/>
        <body name="head" pos="0 0 0.30">
          <geom name="head" type="sphere" pos="0 0 0.10" size="0.10"/>
        </body>

        <body name="left_humerus" pos="0 0.20 0.25">
          <joint name="left_shoulder_pitch" axis="0 -1 0" range="-3.14 1.0"/>
          <joint name="left_shoulder_roll" axis="1 0 0" range="-0.3 3.14"/>
          <geom name="left_humerus" type="box" pos="0 0 -0.15" size="0.05 0.05 0.15"/>
          <body name="left_radius" pos="0 0 -0.30">
            <joint name="left_elbow" axis="0 -1 0" range="0 2.6"/>
            <geom name="left_radius" type="box" pos="0 0 -0.10" size="0.05 0.05 0.10"/>
          </body>
        </body>
        <body name="right_humerus" pos="0 -0.20 0.25">
          <joint name="right_shoulder_pitch" axis="0 -1 0" range="-3.14 1.0"/>
          <joint name="right_shoulder_roll" axis="-1 0 0" range="-0.3 3.14"/>
          <geom name="right_humerus" type="box" pos="0 0 -0.15" size="0.05 0.05 0.15"/>
          <body name="right_radius" pos="0 0 -0.30">
            <joint name="right_elbow" axis="0 -1 0" range="0 2.6"/>
            <geom name="right_radius" type="box" pos="0 0 -0.10" size="0.05 0.05 0.10"/>
            <site name="right_hand" pos="0 0 -0.20" size="0.01" type="sphere"/>
          </body>
        </body>
      </body>

      <body name="left_femur" pos="0 0.10 -0.05">
        <joint name="left_hip_pitch" axis="0 -1 0" range="-0.5 2.0"/>
        <joint name="left_hip_roll" axis="1 0 0" range="-0.5 1.6"/>
        <geom name="left_femur" type="box" pos="0 0 -0.25" size="0.05 0.05 0.25"/>
        <body name="left_tibia" pos="0 0 -0.50">
          <joint name="left_knee" axis="0 1 0" range="0 2.4"/>
          <geom name="left_tibia" type="box" pos="0 0 -0.20" size="0.05 0.05 0.20"/>
          <body name="left_foot" pos="0 0 -0.40">
            <joint name="left_ankle_pitch" axis="0 -1 0" range="-0.8 0.5"/>
            <joint name="left_ankle_roll" axis="1 0 0" range="-0.4 0.4"/>
            <geom name="left_foot" type="box" pos="0 0 -0.01" size="0.085 0.085 0.01"/>
            <site name="left_sole" pos="0 0 -0.02" type="sphere" size="0.005"/>
            <geom name="left_pad_s1" class="pad" pos="0.08 0.08 -0.015"/>
            <geom name="left_pad_s2" class="pad" pos="0.08 -0.08 -0.015"/>
            <geom name="left_pad_s3" class="pad" pos="-0.08 -0.08 -0.015"/>
            <geom name="left_pad_s4" class="pad" pos="-0.08 0.08 -0.015"/>
            <site name="left_s1" class="sensor_site" pos="0.08 0.08 -0.015"/>
            <site name="left_s2" class="sensor_site" pos="0.08 -0.08 -0.015"/>
            <site name="left_s3" class="sensor_site" pos="-0.08 -0.08 -0.015"/>
            <site name="left_s4" class="sensor_site" pos="-0.08 0.08 -0.015"/>
          </body>
        </body>
      </body>
      <body name="right_femur" pos="0 -0.10 -0.05">
        <joint name="right_hip_pitch" axis="0 -1 0" range="-0.5 2.0"/>
        <joint name="right_hip_roll" axis="-1 0 0" range="-0.5 1.6"/>
        <geom name="right_femur" type="box" pos="0 0 -0.25" size="0.05 0.05 0.25"/>
        <body name="right_tibia" pos="0 0 -0.50">
          <joint name="right_knee" axis="0 1 0" range="0 2.4"/>
          <geom name="right_tibia" type="box" pos="0 0 -0.20" size="0.05 0.05 0.20"/>
          <body name="right_foot" pos="0 0 -0.40">
            <joint name="right_ankle_pitch" axis="0 -1 0" range="-0.8 0.5"/>
            <joint name="right_ankle_roll" axis="-1 0 0" range="-0.4 0.4"/>
            <geom name="right_foot" type="box" pos="0 0 -0.01" size="0.085 0.085 0.01"/>
            <site name="right_sole" pos="0 0 -0.02" type="sphere" size="0.005"/>
            <geom name="right_pad_s1" class="pad" pos="0.08 0.08 -0.015"/>
            <geom name="right_pad_s2" class="pad" pos="0.08 -0.08 -0.015"/>
            <geom name="right_pad_s3" class="pad" pos="-0.08 -0.08 -0.015"/>
            <geom name="right_pad_s4" class="pad" pos="-0.08 0.08 -0.015"/>
            <site name="right_s1" class="sensor_site" pos="0.08 0.08 -0.015"/>
            <site name="right_s2" class="sensor_site" pos="0.08 -0.08 -0.015"/>
            <site name="right_s3" class="sensor_site" pos="-0.08 -0.08 -0.015"/>
            <site name="right_s4" class="sensor_site" pos="-0.08 0.08 -0.015"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="left_ankle_pitch" joint="left_ankle_pitch"/>
    <position name="left_ankle_roll" joint="left_ankle_roll"/>
    <position name="left_knee" joint="left_knee"/>
    <position name="left_hip_pitch" joint="left_hip_pitch"/>
    <position name="left_hip_roll" joint="left_hip_roll"/>
    <position name="right_ankle_pitch" joint="right_ankle_pitch"/>
    <position name="right_ankle_roll" joint="right_ankle_roll"/>
    <position name="right_knee" joint="right_knee"/>
    <position name="right_hip_pitch" joint="right_hip_pitch"/>
    <position name="right_hip_roll" joint="right_hip_roll"/>
    <position name="left_shoulder_pitch" joint="left_shoulder_pitch"/>
    <position name="left_shoulder_roll" joint="left_shoulder_roll"/>
    <position name="left_elbow" joint="left_elbow"/>
    <position name="right_shoulder_pitch" joint="right_shoulder_pitch"/>
    <position name="right_shoulder_roll" joint="right_shoulder_roll"/>
    <position name="right_elbow" joint="right_elbow"/>
  </actuator>

  <sensor>
    <touch name="left_s1" site="left_s1"/>
    <touch name="left_s2" site="left_s2"/>
    <touch name="left_s3" site="left_s3"/>
    <touch name="left_s4" site="left_s4"/>
    <touch name="right_s1" site="right_s1"/>
    <touch name="right_s2" site="right_s2"/>
    <touch name="right_s3" site="right_s3"/>
    <touch name="right_s4" site="right_s4"/>
    <subtreecom name="com" body="hip"/>
    <!-- Frames read by the online observer (mjx_biped/tasks/online/observe.py), the same from MJX and native
         MuJoCo: axes are the columns of the frame's rotation matrix; xbody = the body's own frame. -->
    <framexaxis name="root_x" objtype="xbody" objname="hip"/>
    <frameyaxis name="root_y" objtype="xbody" objname="hip"/>
    <framezaxis name="root_z" objtype="xbody" objname="hip"/>
    <framepos name="root_pos" objtype="xbody" objname="hip"/>
    <framepos name="left_sole_pos" objtype="site" objname="left_sole"/>
    <framepos name="right_sole_pos" objtype="site" objname="right_sole"/>
    <framexaxis name="left_sole_x" objtype="site" objname="left_sole"/>
    <frameyaxis name="left_sole_y" objtype="site" objname="left_sole"/>
    <framezaxis name="left_sole_z" objtype="site" objname="left_sole"/>
    <framepos name="left_s1_pos" objtype="site" objname="left_s1"/>
    <framepos name="left_s2_pos" objtype="site" objname="left_s2"/>
    <framepos name="left_s3_pos" objtype="site" objname="left_s3"/>
    <framepos name="left_s4_pos" objtype="site" objname="left_s4"/>
    <framepos name="right_s1_pos" objtype="site" objname="right_s1"/>
    <framepos name="right_s2_pos" objtype="site" objname="right_s2"/>
    <framepos name="right_s3_pos" objtype="site" objname="right_s3"/>
    <framepos name="right_s4_pos" objtype="site" objname="right_s4"/>
  </sensor>
</mujoco>
