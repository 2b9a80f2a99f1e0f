<!-- peg-slot: flywheel's built-in task. A gantry gripper (x, y, z slides and two
     mirrored finger slides) picks a square peg off the table and inserts it into a
     slot with 4 mm clearance per side. The insertion is the precision phase.
     Units: metres, kilograms, seconds. The hand frame's origin is the fingertips'
     lower edge, between the fingers. -->
<mujoco model="peg-slot">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic"/>
  <default>
    <geom condim="4" friction="1 0.005 0.0001" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <default class="wall">
      <geom type="box" rgba="0.15 0.35 0.8 1"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 1.2" dir="0 0 -1" directional="true"/>
    <camera name="overview" pos="0 -0.55 0.45" xyaxes="1 0 0 0 0.6 0.8"/>
    <geom name="table" type="box" pos="0 0 -0.02" size="0.4 0.4 0.02" rgba="0.35 0.35 0.35 1"/>

    <body name="hand" pos="0 0 0" gravcomp="1">
      <joint name="x" type="slide" axis="1 0 0" range="-0.25 0.25" damping="60"/>
      <joint name="y" type="slide" axis="0 1 0" range="-0.25 0.25" damping="60"/>
      <joint name="z" type="slide" axis="0 0 1" range="0 0.3" damping="60"/>
      <inertial pos="0 0 0.06" mass="1" diaginertia="0.005 0.005 0.005"/>
      <geom name="palm" type="box" pos="0 0 0.075" size="0.012 0.045 0.006" rgba="0.8 0.8 0.8 1"/>
      <site name="grip" pos="0 0 0.02" size="0.004" rgba="1 0.5 0 0"/>
      <body name="finger_left" pos="0 0.004 0.02" gravcomp="1">
        <joint name="finger_left" type="slide" axis="0 1 0" range="0 0.03" damping="2"/>
        <geom name="finger_left" type="box" size="0.008 0.004 0.02" mass="0.02" rgba="0.9 0.6 0.2 1"/>
      </body>
      <body name="finger_right" pos="0 -0.004 0.02" gravcomp="1">
        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 0.03" damping="2"/>
        <geom name="finger_right" type="box" size="0.008 0.004 0.02" mass="0.02" rgba="0.9 0.6 0.2 1"/>
      </body>
    </body>

    <body name="peg" pos="-0.1 0 0.03">
      <freejoint name="peg"/>
      <geom name="peg" type="box" size="0.01 0.01 0.03" mass="0.05" rgba="0.85 0.15 0.15 1"/>
    </body>

    <!-- The slot is a mocap body: placed at reset, immovable by contacts. Hole half
         width 0.014 around a peg of half width 0.01; walls 4 cm tall. -->
    <body name="slot" mocap="true" pos="0.1 0 0">
      <geom name="slot_px" class="wall" pos="0.024 0 0.02" size="0.01 0.034 0.02"/>
      <geom name="slot_nx" class="wall" pos="-0.024 0 0.02" size="0.01 0.034 0.02"/>
      <geom name="slot_py" class="wall" pos="0 0.024 0.02" size="0.014 0.01 0.02"/>
      <geom name="slot_ny" class="wall" pos="0 -0.024 0.02" size="0.014 0.01 0.02"/>
    </body>
  </worldbody>
  <contact>
    <exclude body1="hand" body2="finger_left"/>
    <exclude body1="hand" body2="finger_right"/>
  </contact>
  <actuator>
    <position name="x" joint="x" kp="1000" ctrlrange="-0.25 0.25"/>
    <position name="y" joint="y" kp="1000" ctrlrange="-0.25 0.25"/>
    <position name="z" joint="z" kp="1000" ctrlrange="0 0.3"/>
    <position name="finger_left" joint="finger_left" kp="60" ctrlrange="0 0.03"/>
    <position name="finger_right" joint="finger_right" kp="60" ctrlrange="0 0.03"/>
  </actuator>
</mujoco>
