<mujoco model="two-jaw grasper">
  <!-- A 5 mm single-action laparoscopic grasper: two 20 mm jaws (4 mm wide, 1.5 mm thick,
       3 g each) at the end of a 5 mm, 32 cm shaft (70 g with its handle); jaw a is hinged, jaw b
       is fixed to the shaft.
       Body frame: origin at the jaw hinge, shaft along +z, jaws along -z, jaw a opening to +x.
       The shaft is a mocap body (set data.mocap_pos / mocap_quat); jaw a is driven by the
       position actuator grasper_open (ctrl = opening angle, rad: 0 closed, 1.0 fully open; the joint range is given in degrees, MuJoCo's default, 0-57.3), a
       17 mm gap at the tips). The armature stands for the reflected inertia of the jaw drive
       (rod and handle), which keeps the actuator stable at 5 ms steps; the force limit (0.2 N m,
       about 10 N at the jaw tip) is the grip of a typical laparoscopic grasper.
       Points of an organ squeezed by both jaws are grasped (they follow the jaws) and released
       when the jaws open again. -->
  <default>
    <default class="jaw">
      <joint type="hinge" range="0 57.3" armature="1e-5" damping="1e-3" limited="true"/>
      <geom type="box" size="0.002 0.002 0.01" rgba="0.7 0.7 0.72 1" friction="1 0.005 0.0001"/>
    </default>
  </default>
  <worldbody>
    <body name="grasper" mocap="true">
      <inertial pos="0 0 0.2" mass="0.07" diaginertia="1.2e-3 1.2e-3 2e-7"/>
      <geom name="grasper_shaft" type="capsule" size="0.0025 0.16" pos="0 0 0.163"
            rgba="0.2 0.2 0.22 1"/>
      <geom name="grasper_handle" type="cylinder" size="0.009 0.05" pos="0 0 0.373"
            contype="0" conaffinity="0" rgba="0.15 0.15 0.17 1"/>
      <body name="grasper_jaw_a">
        <inertial pos="0.001 0 -0.01" mass="0.003" diaginertia="1e-7 1e-7 1e-8"/>
        <joint name="grasper_jaw_a" class="jaw" axis="0 -1 0"/>
        <geom name="grasper_jaw_a" class="jaw" pos="0.00075 0 -0.01" size="0.00075 0.002 0.01"/>
      </body>
      <body name="grasper_jaw_b">
        <inertial pos="-0.001 0 -0.01" mass="0.003" diaginertia="1e-7 1e-7 1e-8"/>
        <geom name="grasper_jaw_b" class="jaw" pos="-0.00075 0 -0.01" size="0.00075 0.002 0.01"/>
      </body>
    </body>
  </worldbody>
  <contact>
    <exclude body1="grasper_jaw_a" body2="grasper_jaw_b"/>
  </contact>
  <actuator>
    <position name="grasper_open" joint="grasper_jaw_a" kp="0.3" kv="0.004" ctrlrange="0 1.0"
              forcerange="-0.2 0.2"/>
  </actuator>
  <custom>
    <text name="mjbem:instrument:grasper" data="body=grasper; jaws=grasper_jaw_a grasper_jaw_b"/>
  </custom>
</mujoco>
