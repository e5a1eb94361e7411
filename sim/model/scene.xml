<!-- The scene around the headsync head: floor, lights, cameras. The robot is head.xml. -->
<mujoco model="headsync_scene">
  <include file="head.xml"/>

  <!-- 2 ms step and implicitfast (docs/design.md, "The simulated head"); 5 steps per 10 ms control tick -->
  <option timestep="0.002" integrator="implicitfast"/>

  <statistic center="0 0 0.33" extent="0.35"/>

  <visual>
    <!-- No MSAA, coarse sphere tessellation and no shadows (the key light casts none): on a
         software renderer (llvmpipe) shadows cost 3x, the default 0.05 m grid of the planes
         2x, a textured floor 1.7x (sim/model/README.md, "Rendering"); shadowsize applies if
         a light is made to cast. -->
    <quality shadowsize="1024" offsamples="0" numslices="16" numstacks="10"/>
    <global offwidth="640" offheight="480" azimuth="150" elevation="-12"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.35 0.35 0.35" specular="0.1 0.1 0.1"/>
    <rgba haze="0.15 0.25 0.35 1"/>
  </visual>

  <asset>
    <material name="floor" rgba="0.27 0.29 0.32 1" specular="0.1"/>
    <material name="backdrop" rgba="0.30 0.40 0.52 1" specular="0" shininess="0"/>
  </asset>

  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" material="floor" group="1"/>
    <!-- Backdrop walls behind the head instead of a skybox: a textured skybox fills every
         pixel and halves the frame rate of a software renderer (sim/model/README.md). -->
    <geom name="backdrop_back" type="plane" size="3 3 1" pos="-1.2 0 0" zaxis="1 0 0"
          material="backdrop" group="1"/>
    <geom name="backdrop_side" type="plane" size="3 3 1" pos="0 -1.2 0" zaxis="0 1 0"
          material="backdrop" group="1"/>
    <light name="key" pos="0.9 0.5 1.2" dir="-0.6 -0.35 -0.7" directional="true"
           castshadow="false" diffuse="0.55 0.55 0.52"/>
    <light name="fill" pos="0.4 -0.9 0.8" dir="-0.3 0.7 -0.5" directional="true"
           castshadow="false" diffuse="0.25 0.26 0.30"/>
    <!-- front: face-on at eye height; three_quarter: 45 degrees to the head's left, above -->
    <camera name="front" pos="0.58 0 0.41" xyaxes="0 1 0 -0.1 0 1" fovy="40"/>
    <camera name="three_quarter" pos="0.40 0.40 0.48" xyaxes="-0.707 0.707 0 -0.166 -0.166 0.972"
            fovy="40"/>
  </worldbody>
</mujoco>
