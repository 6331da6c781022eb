<!--
  KUKA LBR iiwa 14 R820, written for russ_sim from published kinematics and inertias.
  Every number and where it comes from: README.md in this folder.
  Robot only: the scene (table, phantom, camera) lives in envs/ and russ_sim/scene/.
-->
<mujoco model="iiwa14">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" integrator="implicitfast"/>

  <custom>
    <!-- Rated joint speeds (rad/s); MuJoCo has no velocity limit, the controller reads these. -->
    <numeric name="iiwa14_velocity_limit" data="1.4835 1.4835 1.7453 1.3090 2.2689 2.3562 2.3562"/>
  </custom>

  <default>
    <default class="iiwa">
      <joint axis="0 0 1" damping="0.5"/>
      <default class="j_big">
        <joint range="-2.96706 2.96706"/>
      </default>
      <default class="j_bend">
        <joint range="-2.0944 2.0944"/>
      </default>
      <default class="visual">
        <geom type="capsule" contype="0" conaffinity="0" group="2" material="shell"/>
        <default class="ring">
          <geom type="cylinder" material="accent"/>
        </default>
      </default>
      <default class="collision">
        <geom type="capsule" group="3" contype="1" conaffinity="1" rgba="0.5 0.5 0.6 1"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="shell" rgba="0.86 0.87 0.88 1" specular="0.4" shininess="0.6"/>
    <material name="accent" rgba="1.0 0.42 0.04 1" specular="0.3" shininess="0.4"/>
    <material name="dark" rgba="0.22 0.23 0.25 1" specular="0.2"/>
  </asset>

  <worldbody>
    <body name="base" childclass="iiwa">
      <inertial pos="-0.1 0 0.07" mass="5" diaginertia="0.05 0.06 0.03"/>
      <geom class="visual" type="cylinder" size="0.09 0.075" pos="0 0 0.075" material="dark"/>
      <geom class="visual" type="box" size="0.06 0.07 0.05" pos="-0.1 0 0.05" material="dark"/>
      <geom class="collision" type="cylinder" size="0.09 0.075" pos="0 0 0.075"/>
      <body name="link1" pos="0 0 0.1575">
        <inertial pos="0 -0.03 0.12" mass="5.76" diaginertia="0.0333 0.033 0.0123"/>
        <joint name="joint1" class="j_big"/>
        <geom class="ring" size="0.072 0.008" pos="0 0 0.008"/>
        <geom class="visual" size="0.07" fromto="0 0 0.02 0 0 0.13"/>
        <geom class="visual" type="cylinder" size="0.07 0.07" pos="0 0 0.2025" quat="1 1 0 0"/>
        <geom class="collision" size="0.075" fromto="0 0 0.02 0 0 0.2"/>
        <body name="link2" pos="0 0 0.2025" quat="0 0 1 1">
          <inertial pos="0.0003 0.059 0.042" mass="6.35" diaginertia="0.0305 0.0304 0.011"/>
          <joint name="joint2" class="j_bend"/>
          <geom class="ring" size="0.071 0.006" pos="0 0 0.072"/>
          <geom class="visual" size="0.065" fromto="0 0.03 0 0 0.19 0"/>
          <geom class="collision" size="0.07" fromto="0 0.05 0 0 0.19 0"/>
          <body name="link3" pos="0 0.2045 0" quat="0 0 1 1">
            <inertial pos="0 0.03 0.13" mass="3.5" diaginertia="0.025 0.0238 0.0076"/>
            <joint name="joint3" class="j_big"/>
            <geom class="ring" size="0.067 0.008" pos="0 0 0.008"/>
            <geom class="visual" size="0.063" fromto="0 0 0.02 0 0 0.15"/>
            <geom class="visual" type="cylinder" size="0.065 0.065" pos="0 0 0.2155" quat="1 1 0 0"/>
            <geom class="collision" size="0.068" fromto="0 0 0.02 0 0 0.215"/>
            <body name="link4" pos="0 0 0.2155" quat="1 1 0 0">
              <inertial pos="0 0.067 0.034" mass="3.5" diaginertia="0.017 0.0164 0.006"/>
              <joint name="joint4" class="j_bend"/>
              <geom class="ring" size="0.066 0.006" pos="0 0 0.067"/>
              <geom class="visual" size="0.06" fromto="0 0.03 0 0 0.17 0"/>
              <geom class="collision" size="0.065" fromto="0 0.05 0 0 0.17 0"/>
              <body name="link5" pos="0 0.1845 0" quat="0 0 1 1">
                <inertial pos="0.0001 0.021 0.076" mass="3.5" diaginertia="0.01 0.0087 0.00449"/>
                <joint name="joint5" class="j_big"/>
                <geom class="ring" size="0.062 0.008" pos="0 0 0.008"/>
                <geom class="visual" size="0.058" fromto="0 0 0.02 0 0 0.14"/>
                <geom class="visual" type="cylinder" size="0.06 0.06" pos="0 0 0.2155" quat="1 1 0 0"/>
                <geom class="collision" size="0.062" fromto="0 0 0.02 0 0 0.215"/>
                <body name="link6" pos="0 0 0.2155" quat="1 1 0 0">
                  <inertial pos="0 0.0006 0.0004" mass="1.8" diaginertia="0.0049 0.0047 0.0036"/>
                  <joint name="joint6" class="j_bend"/>
                  <geom class="ring" size="0.061 0.005" pos="0 0 0.061"/>
                  <geom class="visual" type="cylinder" size="0.05 0.025" pos="0 0.045 0" quat="1 1 0 0"/>
                  <geom class="collision" type="sphere" size="0.07"/>
                  <body name="link7" pos="0 0.081 0" quat="0 0 1 1">
                    <inertial pos="0 0 0.02" mass="1.2" diaginertia="0.001 0.001 0.001"/>
                    <joint name="joint7" range="-3.05433 3.05433"/>
                    <geom class="visual" type="cylinder" size="0.045 0.0175" pos="0 0 0.0175" material="dark"/>
                    <geom class="ring" size="0.0455 0.004" pos="0 0 0.041"/>
                    <geom class="collision" type="cylinder" size="0.045 0.0225" pos="0 0 0.0225"/>
                    <site name="flange" pos="0 0 0.045" size="0.005" rgba="1 0 0 1" group="4"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="base" body2="link1"/>
    <exclude body1="base" body2="link2"/>
    <exclude body1="link1" body2="link3"/>
    <exclude body1="link3" body2="link5"/>
    <exclude body1="link4" body2="link6"/>
    <exclude body1="link5" body2="link7"/>
  </contact>

  <actuator>
    <motor name="joint1" joint="joint1" ctrlrange="-320 320" forcerange="-320 320"/>
    <motor name="joint2" joint="joint2" ctrlrange="-320 320" forcerange="-320 320"/>
    <motor name="joint3" joint="joint3" ctrlrange="-176 176" forcerange="-176 176"/>
    <motor name="joint4" joint="joint4" ctrlrange="-176 176" forcerange="-176 176"/>
    <motor name="joint5" joint="joint5" ctrlrange="-110 110" forcerange="-110 110"/>
    <motor name="joint6" joint="joint6" ctrlrange="-40 40" forcerange="-40 40"/>
    <motor name="joint7" joint="joint7" ctrlrange="-40 40" forcerange="-40 40"/>
  </actuator>

  <sensor>
    <jointactuatorfrc name="torque_joint1" joint="joint1"/>
    <jointactuatorfrc name="torque_joint2" joint="joint2"/>
    <jointactuatorfrc name="torque_joint3" joint="joint3"/>
    <jointactuatorfrc name="torque_joint4" joint="joint4"/>
    <jointactuatorfrc name="torque_joint5" joint="joint5"/>
    <jointactuatorfrc name="torque_joint6" joint="joint6"/>
    <jointactuatorfrc name="torque_joint7" joint="joint7"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0.785398 0 -1.5708 0 0 0" ctrl="0 0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
