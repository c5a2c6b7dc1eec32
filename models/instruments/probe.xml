<mujoco model="palpation probe">
  <!-- A 5 mm laparoscopic palpation probe: blunt ball tip (2.5 mm radius) on a 5 mm, 32 cm
       stainless-steel shaft, handle outside the body wall. 65 g in all.
       Body frame: origin at the centre of the tip ball, shaft along +z.
       Driven kinematically: it is a mocap body, set data.mocap_pos / mocap_quat (position
       targets; integrate a velocity command for velocity control). Organs feel it exactly
       (mjbem's prescribed-displacement contact); the force the organ exerts on it is the
       sensor <organ>_probe_force that mjbem.load_scene adds. -->
  <worldbody>
    <body name="probe" mocap="true">
      <inertial pos="0 0 0.2" mass="0.065" diaginertia="1.1e-3 1.1e-3 2e-7"/>
      <geom name="probe_tip" type="sphere" size="0.0025" rgba="0.75 0.75 0.78 1"/>
      <geom name="probe_shaft" type="capsule" size="0.0025 0.16" pos="0 0 0.16"
            rgba="0.75 0.75 0.78 1"/>
      <geom name="probe_handle" type="cylinder" size="0.009 0.05" pos="0 0 0.37"
            contype="0" conaffinity="0" rgba="0.15 0.15 0.17 1"/>
      <site name="probe_tip" size="0.001"/>
    </body>
  </worldbody>
  <custom>
    <text name="mjbem:instrument:probe" data="body=probe"/>
  </custom>
</mujoco>
