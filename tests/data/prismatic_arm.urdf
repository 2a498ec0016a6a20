<?xml version="1.0"?>
<!-- Small test arm: revolute z, prismatic x, revolute about an unaligned axis, fixed camera. -->
<robot name="prismatic_arm">
  <link name="base_link"/>
  <link name="link1"/>
  <link name="link2"/>
  <link name="link3"/>
  <link name="camera_link"/>

  <joint name="joint1" type="revolute">
    <parent link="base_link"/>
    <child link="link1"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" effort="10" velocity="1"/>
  </joint>

  <joint name="slider" type="prismatic">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="0.1 0 0.2" rpy="0.3 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="0" upper="0.5" effort="10" velocity="0.2"/>
  </joint>

  <joint name="joint3" type="revolute">
    <parent link="link2"/>
    <child link="link3"/>
    <origin xyz="0.2 0.05 0" rpy="0 0.4 -0.2"/>
    <axis xyz="0 0.6 0.8"/>
    <limit lower="-1.5" upper="1.5" effort="10" velocity="1"/>
  </joint>

  <joint name="camera_joint" type="fixed">
    <parent link="link3"/>
    <child link="camera_link"/>
    <origin xyz="0.05 0 0.1" rpy="-1.5707963 0 -1.5707963"/>
  </joint>
</robot>
