<!--
  headsync robot head: a pan / tilt / roll neck of three Dynamixel X-series servos in series
  carrying a head with a face. The robot only; scene.xml adds floor, lights and cameras.

  Frame: world z up, the head looks along +x, +y is the head's left.
  Joint signs follow the motion convention of docs/design.md (rotation vector rx pitch, ry yaw,
  rz roll in the head frame x = left, y = up, z = forward):
    pan  (axis +z): positive turns the face to its left   (= +ry)
    tilt (axis +y): positive nods the nose down            (= +rx)
    roll (axis +x): positive tilts the head to its right   (= +rz)

  Servo parameters live in the default classes below, one per Dynamixel model; the
  backend (sim/backend.py) picks a class per joint from the robot profile, sets the joint
  range from the profile's limits and kp / kv from its P / D gains. Values and their sources:
  sim/model/README.md.
-->
<mujoco model="headsync_head">
  <compiler angle="radian" autolimits="true"/>

  <default>
    <geom contype="0" conaffinity="0" group="2"/>
    <!-- Position control of a Dynamixel: duty = gain * error, torque = stall * duty - the
         motor's back-EMF, which MuJoCo gets as joint damping = stall / no-load speed.
         forcerange = stall torque caps the drive, so the speed saturates at the no-load
         speed. kp here is the factory P gain converted (README); the backend overrides it. -->
    <default class="XL330-M288">
      <joint damping="0.048" armature="0.0021" frictionloss="0.004" solreflimit="0.004 1"/>
      <position kp="1.20" kv="0" forcerange="-0.52 0.52"/>
    </default>
    <default class="XL430-W250">
      <joint damping="0.235" armature="0.0050" frictionloss="0.011" solreflimit="0.004 1"/>
      <position kp="5.52" kv="0" forcerange="-1.5 1.5"/>
    </default>
    <default class="XM430-W350">
      <joint damping="0.851" armature="0.045" frictionloss="0.030" solreflimit="0.004 1"/>
      <position kp="18.9" kv="0" forcerange="-4.1 4.1"/>
    </default>
    <default class="servo_case">
      <geom type="box" material="servo" mass="0"/>
    </default>
    <default class="bracket">
      <geom type="box" material="bracket" mass="0"/>
    </default>
  </default>

  <asset>
    <material name="servo" rgba="0.12 0.12 0.13 1" specular="0.3" shininess="0.3"/>
    <material name="bracket" rgba="0.62 0.64 0.68 1" specular="0.5" shininess="0.6"/>
    <material name="pedestal" rgba="0.20 0.22 0.26 1"/>
    <material name="skin" rgba="0.93 0.88 0.80 1" specular="0.2" shininess="0.2"/>
    <material name="eye_white" rgba="0.98 0.98 0.98 1" specular="0.6" shininess="0.8"/>
    <material name="pupil" rgba="0.05 0.07 0.12 1" specular="0.9" shininess="0.9"/>
    <material name="nose" rgba="0.95 0.45 0.15 1"/>
    <material name="mouth" rgba="0.55 0.12 0.14 1"/>
    <material name="ear_left" rgba="0.15 0.40 0.90 1"/>
    <material name="ear_right" rgba="0.90 0.20 0.15 1"/>
    <material name="crest" rgba="0.15 0.70 0.35 1"/>
  </asset>

  <worldbody>
    <body name="base" pos="0 0 0">
      <geom name="pedestal" type="box" size="0.07 0.07 0.01" pos="0 0 0.01" material="pedestal"/>
      <geom name="column" type="cylinder" size="0.018 0.09" pos="0 0 0.11" material="pedestal"/>
      <!-- pan servo, horn up; XL430 case 28.5 x 46.5 x 34 mm -->
      <geom name="pan_servo" class="servo_case" size="0.0233 0.0143 0.017" pos="0 0 0.217"/>

      <body name="pan_link" pos="0 0 0.236">
        <inertial pos="0 0 0.02" mass="0.085" diaginertia="4.0e-5 3.5e-5 2.5e-5"/>
        <joint name="pan" type="hinge" axis="0 0 1" class="XL430-W250" range="-1.2 1.2"/>
        <geom name="pan_horn" type="cylinder" size="0.011 0.002" pos="0 0 0.002" material="bracket"/>
        <geom name="pan_plate" class="bracket" size="0.022 0.03 0.0015" pos="0 0 0.0055"/>
        <!-- tilt servo lying on its side, axis along y -->
        <geom name="tilt_servo" class="servo_case" size="0.017 0.0143 0.0233" pos="0 0 0.030"/>

        <body name="tilt_link" pos="0 0 0.040">
          <inertial pos="0 0 0.018" mass="0.080" diaginertia="3.5e-5 3.5e-5 2.0e-5"/>
          <joint name="tilt" type="hinge" axis="0 1 0" class="XL430-W250" range="-0.6 0.6"/>
          <geom name="tilt_bracket_l" class="bracket" size="0.012 0.0015 0.02" pos="0 0.0175 0.008"/>
          <geom name="tilt_bracket_r" class="bracket" size="0.012 0.0015 0.02" pos="0 -0.0175 0.008"/>
          <geom name="tilt_bridge" class="bracket" size="0.012 0.019 0.0015" pos="0 0 0.0285"/>
          <!-- roll servo standing, horn facing forward (axis along x) -->
          <geom name="roll_servo" class="servo_case" size="0.017 0.0143 0.0233" pos="-0.019 0 0.045"/>

          <body name="roll_link" pos="0 0 0.045">
            <joint name="roll" type="hinge" axis="1 0 0" class="XL430-W250" range="-0.5 0.5"/>
            <!-- Head: a 0.45 kg shell with electronics. Centre of mass 4 cm above the roll
                 axis (8.5 cm above the tilt axis) and 5 mm forward: heads sit on their neck
                 like this, so gravity loads tilt and roll a little. Inertia of a hollow
                 ellipsoid shell plus a compact core (README). -->
            <inertial pos="0.005 0 0.04" mass="0.45" diaginertia="1.45e-3 1.35e-3 1.15e-3"/>
            <geom name="roll_horn" type="cylinder" size="0.011 0.002" pos="0.002 0 0"
                  euler="0 1.5708 0" material="bracket"/>
            <geom name="neck" type="capsule" size="0.017 0.02" pos="0.004 0 0.012" material="skin"/>
            <geom name="skull" type="ellipsoid" size="0.082 0.072 0.092" pos="0 0 0.065"
                  material="skin"/>
            <!-- face on +x -->
            <geom name="eye_left" type="sphere" size="0.016" pos="0.066 0.029 0.082"
                  material="eye_white"/>
            <geom name="eye_right" type="sphere" size="0.016" pos="0.066 -0.029 0.082"
                  material="eye_white"/>
            <geom name="pupil_left" type="sphere" size="0.0075" pos="0.0795 0.031 0.083"
                  material="pupil"/>
            <geom name="pupil_right" type="sphere" size="0.0075" pos="0.0795 -0.031 0.083"
                  material="pupil"/>
            <geom name="brow_left" type="capsule" size="0.0035 0.012" pos="0.070 0.030 0.106"
                  euler="-0.2 1.5708 0" material="pupil"/>
            <geom name="brow_right" type="capsule" size="0.0035 0.012" pos="0.070 -0.030 0.106"
                  euler="0.2 1.5708 0" material="pupil"/>
            <geom name="nose" type="capsule" size="0.009 0.013" pos="0.088 0 0.060"
                  euler="0 1.3 0" material="nose"/>
            <geom name="mouth" type="capsule" size="0.0045 0.02" pos="0.074 0 0.032"
                  euler="1.5708 0 0" material="mouth"/>
            <!-- ears of different colours (left blue, right red) and a green crest from
                 forehead to nape: yaw, pitch and roll are readable at a glance -->
            <geom name="ear_left" type="cylinder" size="0.018 0.005" pos="0 0.074 0.07"
                  euler="1.5708 0 0" material="ear_left"/>
            <geom name="ear_right" type="cylinder" size="0.018 0.005" pos="0 -0.074 0.07"
                  euler="1.5708 0 0" material="ear_right"/>
            <geom name="crest" type="box" size="0.055 0.006 0.012" pos="-0.005 0 0.152"
                  material="crest"/>
            <site name="head_center" pos="0 0 0.065" size="0.005" group="5"/>
            <site name="nose_tip" pos="0.1 0 0.058" size="0.003" group="5"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="pan" joint="pan" class="XL430-W250" ctrlrange="-1.2 1.2"/>
    <position name="tilt" joint="tilt" class="XL430-W250" ctrlrange="-0.6 0.6"/>
    <position name="roll" joint="roll" class="XL430-W250" ctrlrange="-0.5 0.5"/>
  </actuator>

  <sensor>
    <jointpos name="pan_pos" joint="pan"/>
    <jointpos name="tilt_pos" joint="tilt"/>
    <jointpos name="roll_pos" joint="roll"/>
    <jointvel name="pan_vel" joint="pan"/>
    <jointvel name="tilt_vel" joint="tilt"/>
    <jointvel name="roll_vel" joint="roll"/>
    <actuatorfrc name="pan_torque" actuator="pan"/>
    <actuatorfrc name="tilt_torque" actuator="tilt"/>
    <actuatorfrc name="roll_torque" actuator="roll"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0 0" ctrl="0 0 0"/>
  </keyframe>
</mujoco>
