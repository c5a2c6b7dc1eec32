<mujoco model="liver held at its ligaments, palpation probe and grasper">
  <!-- The liver (models/liver) held at its ligaments (the fixed region in its organ.json: the
       bare area against the diaphragm and the falciform ligament), 12 cm above the abdominal
       floor; a palpation probe above its right lobe and a grasper in front of its thin inferior border (8 mm at x = -6 cm), jaws 3 cm short of it.
       Patient frame: x towards the patient's left, y cranial, z anterior (up: supine).
       Load with mjbem.load_scene(path); step with plugin.step(). Plain MuJoCo loads it too
       (without the organ). -->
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
    <camera name="overview" pos="0 -0.42 0.42" xyaxes="1 0 0 0 0.71 0.71"/>
    <camera name="laparoscope" pos="-0.04 -0.2 0.24" xyaxes="1 0 0 0 0.6 0.8" fovy="60"/>
    <geom name="floor" type="plane" size="0.4 0.4 0.01" material="floor"/>
    <!-- what holds the liver, drawn only (no collision): the posterior abdominal wall and the
         diaphragm under its posterior-superior bare area (its held region in organ.json) -->
    <geom name="liver_support" type="ellipsoid" size="0.11 0.06 0.05" pos="-0.01 0.045 0.04"
          contype="0" conaffinity="0" rgba="0.55 0.38 0.36 1"/>
    <frame name="probe_port" pos="-0.05 -0.01 0.24">
      <attach model="probe" body="probe" prefix=""/>
    </frame>
    <!-- the grasper comes from the patient's feet, shaft along -y, jaws opening upwards -->
    <frame name="grasper_port" pos="-0.06 -0.095 0.1475" quat="0.5 0.5 -0.5 0.5">
      <attach model="grasper" body="grasper" prefix=""/>
    </frame>
  </worldbody>

  <custom>
    <text name="mjbem:organ:liver" data="model=../liver; pos=0 0 0.12; instruments=probe grasper"/>
  </custom>
</mujoco>
