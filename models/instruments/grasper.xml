<mujoco model="two-jaw grasper">
  <!-- A 5 mm laparoscopic grasper with parallel jaws: two 20 mm jaws (4 mm wide, 1.5 mm thick,
       3 g each) at the end of a 5 mm, 32 cm shaft (70 g with its handle). Jaw b is fixed to the
       shaft, jaw a slides towards or away from it (0 to 15 mm between the inner faces), so the
       jaws squeeze tissue evenly along their length.
       Body frame: origin on the inner face of jaw b at the shaft end, shaft along +z, jaws along
       -z, jaw a opening to +x.
       The shaft is a mocap body (set data.mocap_pos / mocap_quat); jaw a is driven by the
       position actuator grasper_open (ctrl = gap between the inner faces, m; kp 1000 N/m, force
       limit 10 N: the grip of a typical laparoscopic grasper). The drive's damping (200 N s/m,
       with 2 N s/m of the mechanism) is the joint's, not the actuator's kv: MuJoCo integrates
       joint damping implicitly (implicit, implicitfast, Euler) whether or not the actuator's
       force saturates, while an actuator's kv enters implicitfast's derivative only while its
       force is unclamped; with kv = 200 on the saturated servo the jaw velocity flipped sign
       every step (+-0.19 m/s at 2 ms, the force +-10 N: a bang-bang limit cycle), and commanded
       15 mm open the jaw stayed near 1-5 mm. Saturated, the jaw moves at most 10 N / 202 N s/m
       = 50 mm/s. The armature (1 kg) stands for the reflected inertia of the drive (rod, handle
       and the hand's lever ratio); it keeps the damping inside RK4's explicit limit
       (dt < 2.785 M / c = 14 ms), so the jaw servo is stable at 0.5-10 ms under every
       integrator.
       Organ points squeezed by both jaws are grasped (they follow the jaws); they are let go
       when the jaws open again. -->
  <default>
    <default class="jaw">
      <geom type="box" size="0.00075 0.002 0.01" rgba="0.7 0.7 0.72 1" friction="1 0.005 0.0001"/>
    </default>
  </default>
  <worldbody>
    <body name="grasper" mocap="true">
      <inertial pos="0 0 0.2" mass="0.07" diaginertia="1.2e-3 1.2e-3 2e-7"/>
      <geom name="grasper_shaft" type="capsule" size="0.0025 0.16" pos="0.0015 0 0.163"
            rgba="0.2 0.2 0.22 1"/>
      <geom name="grasper_handle" type="cylinder" size="0.009 0.05" pos="0.0015 0 0.373"
            contype="0" conaffinity="0" rgba="0.15 0.15 0.17 1"/>
      <body name="grasper_jaw_a">
        <inertial pos="0.00075 0 -0.01" mass="0.003" diaginertia="1e-7 1e-7 1e-8"/>
        <joint name="grasper_jaw_a" type="slide" axis="1 0 0" range="0 0.015" armature="1.0"
               damping="202"/>
        <geom name="grasper_jaw_a" class="jaw" pos="0.00075 0 -0.01"/>
      </body>
      <body name="grasper_jaw_b">
        <inertial pos="-0.00075 0 -0.01" mass="0.003" diaginertia="1e-7 1e-7 1e-8"/>
        <geom name="grasper_jaw_b" class="jaw" pos="-0.00075 0 -0.01"/>
      </body>
    </body>
  </worldbody>
  <contact>
    <exclude body1="grasper_jaw_a" body2="grasper_jaw_b"/>
  </contact>
  <actuator>
    <position name="grasper_open" joint="grasper_jaw_a" kp="1000" ctrlrange="0 0.015"
              forcerange="-10 10"/>
  </actuator>
  <custom>
    <text name="mjbem:instrument:grasper" data="body=grasper; jaws=grasper_jaw_a grasper_jaw_b"/>
  </custom>
</mujoco>
