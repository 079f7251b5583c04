<!--
  Universal Robots UR3 (CB3) with a Robotiq Hand-E gripper, built from primitive geoms.

  Written for sb3_conther from public numbers (Universal Robots' UR3 technical specifications and DH parameter
  table, Robotiq's Hand-E manual): UR3 standard DH
  parameters laid out as body offsets the way MuJoCo Menagerie lays out its UR5e, masses
  per link, capsule radii per link, torque and speed limits. Inertias are those of solid
  cylinders of the link's mass, radius and length: close enough for a velocity-controlled
  arm whose weight is cancelled by gravity compensation.

  The base sits on the table top of the scene (z = 0.75 m); the scene file includes this one.
  Joint zero pose: upper arm and forearm horizontal along +x of the base (Menagerie layout,
  not the DH zero; the constant transform between the two is in tests/test_envs_reach.py).
  The Hand-E fingers are fixed half open (12.5 mm each): the reach tasks never grasp, and
  fixed fingers keep the model at six degrees of freedom.
-->
<mujoco model="ur3_hande">
  <compiler angle="radian" autolimits="true"/>
  <option integrator="implicitfast" timestep="0.002"/>

  <default>
    <default class="ur3">
      <!-- armature 0.1 as in Menagerie's UR5e: reflected rotor inertia, and it keeps the
           velocity loop well conditioned for the light wrist links. solreflimit: a stiffer limit
           than MuJoCo's default (time constant 4 ms instead of 20 ms), so a saturating joint stops
           within 0.002 rad of its range. -->
      <joint axis="0 1 0" range="-6.28319 6.28319" armature="0.1" solreflimit="0.004 1"/>
      <site size="0.005" rgba="1 0.5 0 1" group="4"/>
      <default class="link">
        <geom type="capsule" rgba="0.7 0.72 0.75 1" friction="0.8 0.01 0.001"/>
      </default>
      <default class="joint_cap">
        <geom type="cylinder" rgba="0.25 0.45 0.75 1" friction="0.8 0.01 0.001"/>
      </default>
      <default class="gripper">
        <geom type="box" rgba="0.15 0.15 0.17 1" friction="1 0.01 0.001"/>
      </default>
      <!-- force = kv * (ctrl - qvel): a velocity loop per joint, saturated at the UR3 torque
           limits. ctrlrange is the full UR3 speed limit (pi rad/s for the first three joints,
           2 pi rad/s for the wrists); the env scales its actions to a share of it. -->
      <default class="big_joint">
        <velocity kv="100" ctrlrange="-3.14159 3.14159" forcerange="-56 56"/>
      </default>
      <default class="wrist_joint">
        <velocity kv="25" ctrlrange="-6.28319 6.28319" forcerange="-12 12"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base" pos="0 0 0.75" childclass="ur3">
      <inertial pos="0 0 0.04" mass="2.0" diaginertia="0.0034 0.0034 0.0056"/>
      <geom name="base_cyl" class="joint_cap" size="0.075 0.043" pos="0 0 0.043"/>
      <site name="base" pos="0 0 0"/>

      <body name="shoulder" pos="0 0 0.1519" gravcomp="1">
        <inertial pos="0 0 0" mass="2.0" diaginertia="0.0042 0.0042 0.0036"/>
        <joint name="shoulder_pan" axis="0 0 1"/>
        <geom name="shoulder_cap" class="joint_cap" size="0.06 0.055" pos="0 0 -0.01"/>
        <geom name="shoulder_side" class="joint_cap" size="0.06 0.04" pos="0 0.06 0" quat="1 -1 0 0"/>

        <!-- pitch +90 deg: the upper arm points along +x of the base at zero angle -->
        <body name="upper_arm" pos="0 0.1198 0" quat="1 0 1 0" gravcomp="1">
          <inertial pos="0 0 0.1218" mass="3.42" diaginertia="0.0194 0.0194 0.0050"/>
          <joint name="shoulder_lift" range="-3.14159 0"/>
          <geom name="upper_arm_tube" class="link" size="0.054" fromto="0 0 0.05 0 0 0.2"/>

          <body name="forearm" pos="0 -0.0925 0.24365" gravcomp="1">
            <inertial pos="0 0 0.1066" mass="1.26" diaginertia="0.0053 0.0053 0.0010"/>
            <joint name="elbow" range="-3.14159 3.14159"/>
            <geom name="elbow_cap" class="joint_cap" size="0.06 0.06" pos="0 0.03 0" quat="1 -1 0 0"/>
            <geom name="forearm_tube" class="link" size="0.04" fromto="0 0 0.06 0 0 0.185"/>

            <!-- pitch +90 deg again, as in Menagerie's wrist_1_link -->
            <body name="wrist_1" pos="0 0 0.21325" quat="1 0 1 0" gravcomp="1">
              <inertial pos="0 0.04 0" mass="0.8" diaginertia="0.00095 0.00081 0.00095"/>
              <joint name="wrist_1"/>
              <geom name="wrist_1_cap" class="joint_cap" size="0.045 0.045" pos="0 0.025 0" quat="1 -1 0 0"/>

              <body name="wrist_2" pos="0 0.08505 0" gravcomp="1">
                <inertial pos="0 0 0.04" mass="0.8" diaginertia="0.00095 0.00095 0.00081"/>
                <joint name="wrist_2" axis="0 0 1"/>
                <geom name="wrist_2_cap" class="joint_cap" size="0.045 0.04" pos="0 0 0.045"/>

                <body name="wrist_3" pos="0 0 0.08535" gravcomp="1">
                  <inertial pos="0 0.06 0" mass="0.35" diaginertia="0.00014 0.00018 0.00014"/>
                  <joint name="wrist_3"/>
                  <geom name="wrist_3_cap" class="joint_cap" size="0.04 0.03" pos="0 0.045 0" quat="1 -1 0 0"/>
                  <!-- tool flange; its z axis points out of the flange (the DH tool z axis) -->
                  <site name="flange" pos="0 0.0819 0" quat="1 -1 0 0"/>

                  <!-- Robotiq Hand-E: coupler, body (0.11 m with the coupler), two fingers -->
                  <body name="hand_e" pos="0 0.0819 0" quat="1 -1 0 0" gravcomp="1">
                    <inertial pos="0 0 0.055" mass="0.94" diaginertia="0.0013 0.0013 0.00066"/>
                    <geom name="hand_e_coupler" class="joint_cap" size="0.0375 0.0055" pos="0 0 0.0055"
                          rgba="0.1 0.1 0.1 1"/>
                    <geom name="hand_e_body" class="gripper" size="0.0375 0.025 0.0495" pos="0 0 0.0605"/>
                    <geom name="hand_e_finger_left" class="gripper" size="0.006 0.011 0.0225"
                          pos="0.0185 0 0.1325" rgba="0.55 0.55 0.58 1"/>
                    <geom name="hand_e_finger_right" class="gripper" size="0.006 0.011 0.0225"
                          pos="-0.0185 0 0.1325" rgba="0.55 0.55 0.58 1"/>
                    <!-- tool centre point between the fingertip pads, 0.146 m from the flange -->
                    <site name="tcp" pos="0 0 0.146"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <velocity name="shoulder_pan" class="big_joint" joint="shoulder_pan"/>
    <velocity name="shoulder_lift" class="big_joint" joint="shoulder_lift"/>
    <velocity name="elbow" class="big_joint" joint="elbow" forcerange="-28 28"/>
    <velocity name="wrist_1" class="wrist_joint" joint="wrist_1"/>
    <velocity name="wrist_2" class="wrist_joint" joint="wrist_2"/>
    <velocity name="wrist_3" class="wrist_joint" joint="wrist_3"/>
  </actuator>
</mujoco>
