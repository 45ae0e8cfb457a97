<!--
  Tabletop scene shared by every task of the efn-jax MJX suites.

  * table: a plane at z = 0 (collides with objects only)
  * gripper: an x/y/z slide-jointed carriage (gravity-compensated) carrying two capsule fingers on
    slide joints that close along y; position servos on all five joints
  * four free objects, distinct in shape, size and colour
  * four target regions: mocap bodies holding flat coloured sites (no collision), so that the env
    can jitter them per episode

  Collision bits: table contype 1 / conaffinity 2, objects 2 / 7, fingers 4 / 2, so only
  finger-object, object-table and object-object pairs are ever checked. Visual geoms use 0 / 0.
  Solver settings are tuned for MJX: Newton with few iterations, pyramidal cone, no Euler damping.
  Joint order (qpos): gx gy gz finger_l finger_r, then 4 free joints (7 each).
  Actuator order (ctrl): x y z finger_l finger_r.
-->
<mujoco model="efn_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" iterations="4" ls_iterations="8" cone="pyramidal" gravity="0 0 -9.81">
    <flag eulerdamp="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" solref="0.02 1" solimp="0.9 0.95 0.001"/>
    <default class="object">
      <geom type="box" contype="2" conaffinity="7" condim="3" friction="1.0 0.005 0.0001"/>
    </default>
    <default class="finger">
      <geom type="capsule" contype="4" conaffinity="2" condim="3" friction="1.5 0.005 0.0001" mass="0.05"/>
      <joint type="slide" range="0 0.05" damping="4" armature="0.01"/>
    </default>
    <default class="region">
      <site type="cylinder" size="0.045 0.0008" group="1"/>
    </default>
  </default>

  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.45 0.35" rgb2="0.5 0.4 0.3" width="256" height="256"/>
    <material name="table" texture="grid" texrepeat="6 6" reflectance="0.05"/>
  </asset>

  <worldbody>
    <light pos="0 -0.4 1.2" dir="0 0.3 -1" diffuse="0.8 0.8 0.8"/>
    <camera name="front" pos="0 -0.75 0.55" xyaxes="1 0 0 0 0.6 0.8"/>
    <camera name="top" pos="0 0 1.0" xyaxes="1 0 0 0 1 0"/>
    <geom name="table" type="plane" size="0.5 0.4 0.01" material="table" contype="1" conaffinity="2" condim="3" friction="1.0 0.005 0.0001"/>

    <!-- gripper: the carriage origin is the grasp point (finger centres) -->
    <body name="carriage" pos="0 0 0" gravcomp="1">
      <joint name="gx" type="slide" axis="1 0 0" range="-0.35 0.35" damping="10"/>
      <joint name="gy" type="slide" axis="0 1 0" range="-0.3 0.3" damping="10"/>
      <joint name="gz" type="slide" axis="0 0 1" range="0.03 0.35" damping="10"/>
      <geom name="palm" type="box" pos="0 0 0.034" size="0.014 0.07 0.008" mass="0.5" rgba="0.25 0.25 0.28 1"/>
      <geom name="wrist" type="capsule" fromto="0 0 0.042 0 0 0.12" size="0.012" mass="0.05" rgba="0.35 0.35 0.38 1"/>
      <body name="finger_l" pos="0 0.055 0" gravcomp="1">
        <joint name="finger_l" class="finger" axis="0 -1 0"/>
        <geom name="finger_l" class="finger" fromto="0 0 -0.02 0 0 0.026" size="0.008" rgba="0.8 0.8 0.82 1"/>
      </body>
      <body name="finger_r" pos="0 -0.055 0" gravcomp="1">
        <joint name="finger_r" class="finger" axis="0 1 0"/>
        <geom name="finger_r" class="finger" fromto="0 0 -0.02 0 0 0.026" size="0.008" rgba="0.8 0.8 0.82 1"/>
      </body>
    </body>

    <!-- objects (initial poses are overwritten at every reset) -->
    <body name="red_cube" pos="-0.2 0.1 0.02">
      <freejoint name="red_cube"/>
      <geom name="red_cube" class="object" size="0.02 0.02 0.02" mass="0.08" rgba="0.85 0.15 0.12 1"/>
    </body>
    <body name="green_box" pos="-0.07 0.15 0.045">
      <freejoint name="green_box"/>
      <geom name="green_box" class="object" size="0.02 0.02 0.045" mass="0.1" rgba="0.15 0.7 0.2 1"/>
    </body>
    <body name="blue_block" pos="0.07 0.1 0.015">
      <freejoint name="blue_block"/>
      <geom name="blue_block" class="object" size="0.035 0.028 0.015" mass="0.08" rgba="0.15 0.3 0.85 1"/>
    </body>
    <body name="yellow_bar" pos="0.2 0.15 0.016">
      <freejoint name="yellow_bar"/>
      <geom name="yellow_bar" class="object" size="0.055 0.016 0.016" mass="0.07" rgba="0.92 0.8 0.1 1"/>
    </body>

    <!-- target regions -->
    <body name="red_plate" mocap="true" pos="-0.22 -0.15 0.0008">
      <site name="red_plate" class="region" rgba="0.9 0.3 0.3 1"/>
    </body>
    <body name="green_plate" mocap="true" pos="-0.075 -0.15 0.0008">
      <site name="green_plate" class="region" rgba="0.3 0.85 0.35 1"/>
    </body>
    <body name="blue_plate" mocap="true" pos="0.075 -0.15 0.0008">
      <site name="blue_plate" class="region" rgba="0.35 0.45 0.95 1"/>
    </body>
    <body name="white_tray" mocap="true" pos="0.22 -0.15 0.0008">
      <site name="white_tray" class="region" rgba="0.92 0.92 0.9 1"/>
    </body>
  </worldbody>

  <actuator>
    <position name="x" joint="gx" kp="1500" dampratio="1" ctrlrange="-0.35 0.35"/>
    <position name="y" joint="gy" kp="1500" dampratio="1" ctrlrange="-0.3 0.3"/>
    <position name="z" joint="gz" kp="1500" dampratio="1" ctrlrange="0.03 0.35"/>
    <position name="finger_l" joint="finger_l" kp="300" dampratio="1" ctrlrange="0 0.05" forcerange="-15 15"/>
    <position name="finger_r" joint="finger_r" kp="300" dampratio="1" ctrlrange="0 0.05" forcerange="-15 15"/>
  </actuator>
</mujoco>
