<!--
  russ_sim scene: world, table, lights, camera and mount points only. The robot
  (assets/iiwa14/iiwa14.xml), probe (assets/iiwa14/probe_holder.xml) and phantom
  (assets/arm_phantom/arm_phantom.xml) are attached by russ_sim.scene at the sites
  below, never copied. World frame = robot base frame {b} (z up, table top at z = 0).
-->
<mujoco model="russ_scene">
  <compiler angle="radian" autolimits="true"/>
  <!-- Elliptic friction cones: pyramidal ones let the capsule face chatter off the heightfield. -->
  <option timestep="0.001" integrator="implicitfast" cone="elliptic" impratio="1"/>
  <size memory="16M"/>
  <visual>
    <!-- Sensor rendering: no shadow map, no multisampling (10x cheaper on a CPU). Primitives
         (the robot's capsules and cylinders) tessellated with 20 slices and 10 stacks instead
         of MuJoCo's 28 and 16: the Kinect frame's robot layer renders in 0.6-0.8x the time, and a
         link's outline moves by < 0.2 px (a 65 mm radius at 1.2 m is 14 px; the chord sags 1.2 %). -->
    <quality shadowsize="0" offsamples="0" numslices="20" numstacks="10"/>
    <global offwidth="2048" offheight="1536" fovy="50"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0.1 0.1 0.1"/>
    <map znear="0.01" zfar="20"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.78 0.80 0.84" rgb2="0.45 0.48 0.52" width="64" height="64"/>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.55 0.56 0.58" rgb2="0.48 0.49 0.51" width="256" height="256"/>
    <material name="floor" texture="floor" texrepeat="8 8" reflectance="0"/>
    <material name="table" rgba="0.92 0.92 0.90 1" specular="0.1"/>
    <material name="pedestal" rgba="0.30 0.31 0.33 1"/>
  </asset>
  <worldbody>
    <light name="ceiling" pos="0.6 0 2.2" dir="0 0 -1" directional="true" castshadow="false" diffuse="0.55 0.55 0.55"/>
    <light name="fill" pos="1.6 -1.2 1.4" dir="-0.6 0.5 -0.5" directional="true" castshadow="false" diffuse="0.25 0.25 0.25"/>
    <!-- size[2] is the plane's render grid spacing: one quad. The lights are all directional, so a
         finer grid draws the same image with 29k more triangles (measured: 0.83x the render time). -->
    <geom name="floor" type="plane" size="3 3 3" pos="0 0 -0.75" material="floor" group="1"/>
    <geom name="robot_pedestal" type="box" size="0.2 0.2 0.375" pos="-0.05 0 -0.375" material="pedestal" group="1"/>
    <geom name="table" type="box" size="0.45 0.6 0.375" pos="0.65 0 -0.375" material="table" group="1"/>
    <site name="robot_mount" pos="0 0 0" size="0.005" group="5"/>
    <!-- Phantom on the table, arm axis along world y; the env moves it (mocap). -->
    <site name="phantom_mount" pos="0.58 0 0.012" quat="0.70710678 0 0 0.70710678" size="0.005" group="5"/>
    <!-- Azure Kinect-like colour camera, 4:3 mode (2048x1536: 90 x 74.3 deg), looking at robot and phantom. -->
    <camera name="kinect" mode="fixed" pos="1.10 0 0.80" xyaxes="0 1 0 -0.7328 0 0.6805" fovy="74.3"/>
  </worldbody>
</mujoco>
