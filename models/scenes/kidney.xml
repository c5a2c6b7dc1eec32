<mujoco model="kidney on its support under the liver's edge (Zhu and Gu 2012, Fig. 11)">
  <!-- The kidney (models/kidney) lying on its support (the posterior abdominal wall: its
       posterior surface and hilum are held, the fixed region in its organ.json), under the
       inferior edge of the right lobe of the liver (models/liver, held at its ligaments). The
       retraction task of Fig. 11: grasp the liver's edge with the grasper, lift it, touch the
       kidney beneath with the probe. The organs do not collide with each other.
       Patient frame: x towards the patient's left, y cranial, z anterior (up: supine). -->
  <compiler autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>

  <asset>
    <model name="probe" file="../instruments/probe.xml"/>
    <model name="grasper" file="../instruments/grasper.xml"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.30 0.32 0.34" rgb2="0.25 0.27 0.29"
             width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="8 8" reflectance="0"/>
    <!-- a dim abdominal-cavity background instead of black beyond the floor -->
    <texture name="cavity" type="skybox" builtin="gradient" rgb1="0.42 0.30 0.28" rgb2="0.10 0.07 0.07"
             width="256" height="256"/>
  </asset>

  <worldbody>
    <!-- no shadows: a laparoscope lights the cavity from beside its lens, so little of the
         shadows shows; and offscreen (software GL) they double the cost of a frame -->
    <light pos="0 -0.3 0.8" dir="0 0.35 -1" diffuse="0.8 0.8 0.8" castshadow="false"/>
    <light pos="0.3 0.2 0.6" dir="-0.4 -0.2 -1" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <camera name="overview" pos="-0.02 -0.45 0.36" xyaxes="1 0 0 0 0.62 0.78"/>
    <camera name="laparoscope" pos="-0.07 -0.2 0.12" xyaxes="1 0 0 0 0.3 0.95" fovy="60"/>
    <geom name="floor" type="plane" size="0.4 0.4 0.01" material="floor"/>
    <!-- posterior abdominal wall under the kidney (psoas, quadratus lumborum) -->
    <geom name="support" type="box" size="0.05 0.08 0.007" pos="-0.07 -0.05 0.007"
          rgba="0.55 0.35 0.3 1"/>
    <frame name="probe_port" pos="-0.07 -0.09 0.11" quat="0.966 0.259 0 0">
      <attach model="probe" body="probe" prefix=""/>
    </frame>
    <frame name="grasper_port" pos="-0.06 -0.095 0.1475" quat="0.5 0.5 -0.5 0.5">
      <attach model="grasper" body="grasper" prefix=""/>
    </frame>
  </worldbody>

  <custom>
    <text name="mjbem:organ:liver" data="model=../liver; pos=0 0 0.12"/>
    <text name="mjbem:organ:kidney" data="model=../kidney; pos=-0.07 -0.05 0.0305"/>
  </custom>
</mujoco>
