<!-- Trimmed from MuJoCo Menagerie, ufactory_xarm7/xarm7.xml (see NOTICE): the bodies' positions and
     orientations, the joints' axes and ranges, the finger pads and the TCP site, as published; the
     meshes, materials, inertials, actuators, tendons and equality constraints are left out. -->
<mujoco model="xarm7">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="xarm7">
      <joint axis="0 0 1" range="-6.28319 6.28319"/>
      <default class="driver">
        <joint range="0 0.85"/>
      </default>
      <default class="follower">
        <joint range="0 0.85"/>
      </default>
      <default class="pad_box1">
        <geom type="box" size="0.015 0.002 0.0095"/>
      </default>
      <default class="pad_box2">
        <geom type="box" size="0.015 0.002 0.0095"/>
      </default>
    </default>
  </default>
  <worldbody>
    <body name="link_base" pos="0 0 .12" childclass="xarm7">
      <body name="link1" pos="0 0 0.267">
        <joint name="joint1"/>
        <body name="link2" quat="1 -1 0 0">
          <joint name="joint2" range="-2.059 2.0944"/>
          <body name="link3" pos="0 -0.293 0" quat="1 1 0 0">
            <joint name="joint3"/>
            <body name="link4" pos="0.0525 0 0" quat="1 1 0 0">
              <joint name="joint4" range="-0.19198 3.927"/>
              <body name="link5" pos="0.0775 -0.3425 0" quat="1 1 0 0">
                <joint name="joint5"/>
                <body name="link6" quat="1 1 0 0">
                  <joint name="joint6" range="-1.69297 3.14159"/>
                  <body name="link7" pos="0.076 0.097 0" quat="1 -1 0 0">
                    <joint name="joint7"/>
                    <body name="xarm_gripper_base_link" quat="0 0 0 1">
                      <body name="left_outer_knuckle" pos="0 0.035 0.059098">
                        <joint name="left_driver_joint" axis="1 0 0" class="driver"/>
                        <body name="left_finger" pos="0 0.035465 0.042039">
                          <joint name="left_finger_joint" axis="-1 0 0" class="follower"/>
                          <geom class="pad_box1" name="left_finger_pad_1" pos="0 -0.024003 0.032"/>
                          <geom class="pad_box2" name="left_finger_pad_2" pos="0 -0.024003 0.050"/>
                        </body>
                      </body>
                      <body name="left_inner_knuckle" pos="0 0.02 0.074098">
                        <joint name="left_inner_knuckle_joint" axis="1 0 0" range="0 0.85"/>
                      </body>
                      <body name="right_outer_knuckle" pos="0 -0.035 0.059098">
                        <joint name="right_driver_joint" axis="-1 0 0" class="driver"/>
                        <body name="right_finger" pos="0 -0.035465 0.042039">
                          <joint name="right_finger_joint" axis="1 0 0" class="follower"/>
                          <geom class="pad_box1" name="right_finger_pad_1" pos="0 0.024003 0.032"/>
                          <geom class="pad_box2" name="right_finger_pad_2" pos="0 0.024003 0.050"/>
                        </body>
                      </body>
                      <body name="right_inner_knuckle" pos="0 -0.02 0.074098">
                        <joint name="right_inner_knuckle_joint" axis="-1 0 0" range="0 0.85"/>
                      </body>
                      <site name="link_tcp" pos="0 0 .172"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
