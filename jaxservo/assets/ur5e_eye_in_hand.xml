<!--
  jaxservo's eye-in-hand arm: a UR5e-class 6-DOF arm with a camera on its flange,
  and the paper's target (a 2 cm black square on a plate) plus an optional cuboid.

  Kinematics: Universal Robots' published DH parameters of the UR5e
    (d1 = 0.1625, a2 = -0.425, a3 = -0.3922, d4 = 0.1333, d5 = 0.0997, d6 = 0.0996 m;
     alpha = pi/2, 0, 0, pi/2, -pi/2, 0). Body i holds joint i about its local z;
    the fixed transform to body i+1 is Tz(d_i) Tx(a_i) Rx(alpha_i).
  Dynamics: UR's published link masses (3.761, 8.058, 2.846, 1.37, 1.3, 0.365 kg) and
    centres of mass (DH frame i, moved into body i here); inertias are uniform
    solid-cylinder approximations of each link (radius, length in the comments).
    Armature models the geared rotor inertia; damping the joint viscous friction.
  Limits: joint ranges +-2 pi (elbow +-pi), motor torques 150 Nm (joints 1-3) and
    28 Nm (joints 4-6), the UR5e's size-3 and size-1 joints. jaxservo loads the model
    with the limit constraint disabled by default (it flags episodes instead), so that
    the rollout stays differentiable (no constraint solver in the loop).
  No contacts: every geom has contype = conaffinity = 0.
  Rendering (jaxservo.render): the robot's geoms are in group 2; the world camera
    "probe" has the eye's intrinsics and is posed by the renderer.
  Camera: MuJoCo cameras look along -z with +y up; "eye" is rotated by pi about the
    flange's x axis, so its optical axis (the paper's z) is the flange's z. Its site
    "eye_site" has the same pose (mjx.kinematics fills sites, not cameras).
    fovy = 2 atan(512 / 2264.15) = 25.484 deg: the FLEA3 with a 12 mm lens, 1280 x 1024.
-->
<mujoco model="jaxservo_ur5e_eye_in_hand">
  <compiler angle="radian" autolimits="true"/>
  <!-- Joint damping is integrated explicitly (eulerdamp off): stable here, since
       damping dt / inertia < 0.01, and it saves a second factorisation per step. -->
  <option timestep="0.001" integrator="Euler" jacobian="sparse" gravity="0 0 -9.81">
    <flag eulerdamp="disable"/>
  </option>
  <size memory="1M"/>

  <visual>
    <global offwidth="1280" offheight="1024"/>
    <quality shadowsize="0"/>
  </visual>

  <default>
    <geom contype="0" conaffinity="0" group="1"/>
    <joint type="hinge" axis="0 0 1"/>
    <default class="big">
      <joint range="-6.283185 6.283185" armature="0.2" damping="1.0"/>
      <motor ctrlrange="-150 150"/>
    </default>
    <default class="small">
      <joint range="-6.283185 6.283185" armature="0.05" damping="0.2"/>
      <motor ctrlrange="-28 28"/>
    </default>
  </default>

  <asset>
    <material name="arm" rgba="0.7 0.72 0.75 1"/>
    <material name="joint" rgba="0.2 0.35 0.6 1"/>
    <material name="black" rgba="0 0 0 1" specular="0" shininess="0"/>
    <material name="plate" rgba="0.95 0.95 0.95 1" specular="0" shininess="0"/>
    <material name="table" rgba="0.55 0.45 0.35 1"/>
    <material name="cuboid" rgba="0.85 0.85 0.8 1"/>
  </asset>

  <worldbody>
    <light name="top" pos="0.4 0 1.5" dir="0 0 -1" directional="false"/>
    <!-- The floor is below the table top (a shared plane would z-fight in images). -->
    <geom name="floor" type="plane" pos="0 0 -0.02" size="2 2 0.01" rgba="0.3 0.3 0.3 1"/>
    <geom name="table" type="box" pos="0.45 0.1 -0.01" size="0.2 0.2 0.01" material="table"/>

    <!-- The paper's target: a 2 cm black square on a white plate, on the table.
         Site "target": the square's centre on its top face, normal +z. Static
         objects are geoms of the world body: bodies would lengthen every step.
         The square is 2 um thick (a thicker one's sides widen it in tilted images:
         20 um did by 0.05 px) and floats 0.2 mm above the plate (no shadows are rendered). "marker" is a
         white dot 3 mm wide on it, 45 % of the way from vertex 1 (the target frame's
         (-1, -1) cm corner) to the centre: it labels vertex 1 in images. -->
    <geom name="plate" type="box" pos="0.45 0.1 0.00125" size="0.05 0.05 0.00125" material="plate"/>
    <geom name="square" type="box" pos="0.45 0.1 0.002699" size="0.01 0.01 0.000001" material="black"/>
    <geom name="marker" type="cylinder" pos="0.4445 0.0945 0.00271" size="0.0015 0.00001" material="plate"/>
    <site name="target" pos="0.45 0.1 0.0027" size="0.002"/>

    <!-- Optional target: a 4 x 3 x 2 cm cuboid; site "cuboid" at its centre. -->
    <geom name="cuboid" type="box" pos="0.45 -0.15 0.01" size="0.02 0.015 0.01" material="cuboid"/>
    <site name="cuboid" pos="0.45 -0.15 0.01" size="0.002"/>

    <!-- A world camera with the eye's intrinsics, for images from any pose
         (jaxservo.render sets its pose; the robot's geoms, group 2, are hidden). -->
    <camera name="probe" pos="0.45 0.1 0.5" quat="1 0 0 0" fovy="25.48434949" resolution="1280 1024"/>

    <geom group="2" name="base" type="cylinder" size="0.075 0.04" pos="0 0 0.04" material="arm"/>
      <!-- link 1, shoulder: r 0.06, l 0.12 -->
      <body name="shoulder_link" pos="0 0 0">
        <joint name="shoulder_pan" class="big"/>
        <inertial mass="3.761" pos="0 -0.00193 0.13689" quat="0.707107 0.707107 0 0"
                  diaginertia="0.00790 0.00790 0.00677"/>
        <geom group="2" type="capsule" fromto="0 0 0.08 0 0 0.1625" size="0.06" material="joint"/>
        <!-- link 2, upper arm: r 0.054, l 0.425 -->
        <body name="upper_arm_link" pos="0 0 0.1625" quat="0.707107 0.707107 0 0">
          <joint name="shoulder_lift" class="big"/>
          <inertial mass="8.058" pos="-0.2125 0 0.11336" diaginertia="0.0117 0.127 0.127"/>
          <geom group="2" type="capsule" fromto="0 0 0.138 -0.425 0 0.138" size="0.054" material="arm"/>
          <!-- link 3, forearm: r 0.04, l 0.392 -->
          <body name="forearm_link" pos="-0.425 0 0">
            <joint name="elbow" class="big" range="-3.141593 3.141593"/>
            <inertial mass="2.846" pos="-0.2422 0 0.0265" diaginertia="0.00228 0.0376 0.0376"/>
            <geom group="2" type="capsule" fromto="0 0 0.02 -0.3922 0 0.02" size="0.04" material="arm"/>
            <!-- link 4, wrist 1: r 0.045, l 0.12 -->
            <body name="wrist_1_link" pos="-0.3922 0 0">
              <joint name="wrist_1" class="small"/>
              <inertial mass="1.37" pos="0 -0.01634 0.1315" quat="0.707107 0.707107 0 0"
                        diaginertia="0.00234 0.00234 0.00139"/>
              <geom group="2" type="capsule" fromto="0 0 0.02 0 0 0.1333" size="0.045" material="joint"/>
              <!-- link 5, wrist 2: r 0.045, l 0.12 -->
              <body name="wrist_2_link" pos="0 0 0.1333" quat="0.707107 0.707107 0 0">
                <joint name="wrist_2" class="small"/>
                <inertial mass="1.3" pos="0 0.01634 0.0979" quat="0.707107 -0.707107 0 0"
                          diaginertia="0.00234 0.00234 0.00139"/>
                <geom group="2" type="capsule" fromto="0 0 0 0 0 0.0997" size="0.045" material="joint"/>
                <!-- link 6, wrist 3: r 0.0375, l 0.05 -->
                <body name="wrist_3_link" pos="0 0 0.0997" quat="0.707107 -0.707107 0 0">
                  <joint name="wrist_3" class="small"/>
                  <inertial mass="0.365" pos="0 0 0.098441" diaginertia="0.000204 0.000204 0.000257"/>
                  <geom group="2" type="cylinder" fromto="0 0 0.06 0 0 0.0996" size="0.0375" material="arm"/>
                  <!-- The tool flange (DH frame 6) and the camera on it: sites and a camera
                       of wrist_3_link rather than child bodies (a shallower tree is a
                       cheaper step). Hand-eye transform T_flange_camera: the camera
                       6 cm off the flange axis and 3.5 cm out, optical axis = flange z. -->
                  <site name="flange" pos="0 0 0.0996" size="0.005"/>
                  <geom group="2" name="camera" type="box" size="0.015 0.015 0.02" pos="0 0.06 0.1146" material="black"/>
                  <camera name="eye" pos="0 0.06 0.1346" quat="0 1 0 0" fovy="25.48434949" resolution="1280 1024"/>
                  <site name="eye_site" pos="0 0.06 0.1346" quat="0 1 0 0" size="0.003"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
  </worldbody>

  <actuator>
    <motor name="shoulder_pan" joint="shoulder_pan" class="big"/>
    <motor name="shoulder_lift" joint="shoulder_lift" class="big"/>
    <motor name="elbow" joint="elbow" class="big"/>
    <motor name="wrist_1" joint="wrist_1" class="small"/>
    <motor name="wrist_2" joint="wrist_2" class="small"/>
    <motor name="wrist_3" joint="wrist_3" class="small"/>
  </actuator>
</mujoco>
