<!--
  Linear ultrasound probe in its holder, mounted on the iiwa flange (russ_sim).
  Frame of the root body = flange frame {f}. The holder is a pure translation along
  flange z (identity rotation, as in the paper's T^f_p). Dimensions: README.md.
  Site `probe` = frame {p}: centre of the element face; x normal to the image plane,
  y along the 37.5 mm aperture, z along the beam into tissue.
-->
<mujoco model="probe_holder">
  <compiler angle="radian"/>
  <default>
    <default class="probe_visual">
      <geom contype="0" conaffinity="0" group="2"/>
    </default>
  </default>
  <asset>
    <material name="holder" rgba="0.16 0.17 0.19 1" specular="0.3"/>
    <material name="probe_housing" rgba="0.93 0.93 0.95 1" specular="0.4"/>
    <material name="probe_lens" rgba="0.35 0.55 0.75 1" specular="0.5"/>
  </asset>
  <worldbody>
    <body name="probe_holder">
      <!-- Aluminium mount plate + 3D-printed clamp: 0.25 kg, 60 mm long. -->
      <inertial pos="0 0 0.03" mass="0.25" diaginertia="2.2e-4 2.2e-4 1.2e-4"/>
      <geom class="probe_visual" type="cylinder" size="0.035 0.005" pos="0 0 0.005" material="holder"/>
      <geom class="probe_visual" type="box" size="0.016 0.028 0.025" pos="0 0 0.035" material="holder"/>
      <geom name="holder_collision" type="box" size="0.02 0.03 0.03" pos="0 0 0.03" group="3"
            contype="1" conaffinity="1"/>
      <!-- Touch zone of the protective stop: the collision box grown by 5 mm (a contact point
           lies between the two surfaces, so a penetrating one can sit just outside the geom). -->
      <site name="holder_touch" type="box" size="0.025 0.035 0.035" pos="0 0 0.03" group="5"/>
      <body name="us_probe" pos="0 0 0.06">
        <!-- Linear probe: 0.15 kg, housing 18 × 46 × 85 mm, cylindrical lens (axis along y). -->
        <inertial pos="0 0 0.04" mass="0.15" diaginertia="1.0e-4 8.5e-5 3.0e-5"/>
        <geom class="probe_visual" type="box" size="0.009 0.023 0.032" pos="0 0 0.032" material="probe_housing"/>
        <geom class="probe_visual" type="box" size="0.0075 0.0215 0.0105" pos="0 0 0.0745" material="probe_housing"/>
        <geom class="probe_visual" type="cylinder" size="0.006 0.015" pos="0 0 -0.012" material="holder"/>
        <geom name="probe_housing_collision" type="box" size="0.009 0.023 0.038" pos="0 0 0.038" group="3"
              contype="1" conaffinity="1"/>
        <!-- Element face: capsule along the aperture (r 3 mm: a 6 mm elevation lens); its lowest line is the face (z = 0.085). -->
        <geom name="probe_face" type="capsule" size="0.003 0.01875" pos="0 0 0.082" quat="1 1 0 0"
              material="probe_lens" group="2" contype="1" conaffinity="3" condim="1"/>
        <site name="probe" pos="0 0 0.085" size="0.003" rgba="0 0.6 1 1" group="4"/>
        <!-- Touch zone of the protective stop: housing and face (z 0 … 0.085) grown by 5 mm. -->
        <site name="probe_touch" type="box" size="0.014 0.028 0.0475" pos="0 0 0.0425" group="5"/>
      </body>
    </body>
  </worldbody>
  <sensor>
    <!-- Normal contact force on the probe and on its holder (N), read every physics step by the
         protective stop (russ_sim.control.safety). -->
    <touch name="probe_touch" site="probe_touch"/>
    <touch name="holder_touch" site="holder_touch"/>
  </sensor>
</mujoco>
