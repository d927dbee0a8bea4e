<?xml version="1.0"?>
<!-- UFactory xArm6, kinematics and link inertials as published (geoservo docs/equations.md section 6).
     Visual and collision shapes are simple primitives. Frame "link6" is the flange.
     The tool load (0.028 kg) is a fixed link at the flange. Joint armature (reflected rotor
     inertia) is not part of URDF: geoservo adds it to both the MuJoCo plant and the pinocchio
     model from its settings (geoservo.robot.ArmParameters). -->
<robot name="xarm6">
  <link name="link_base">
    <inertial><origin xyz="0 0 0.09" rpy="0 0 0"/><mass value="2.7"/>
      <inertia ixx="0.00494" ixy="0" ixz="0" iyy="0.00494" iyz="0" izz="0.00239"/></inertial>
    <visual><origin xyz="0 0 0.09" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.18"/></geometry></visual>
  </link>
  <joint name="joint1" type="revolute">
    <parent link="link_base"/><child link="link1"/>
    <origin xyz="0 0 0.267" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.28318" upper="6.28318" effort="50" velocity="3.14"/>
  </joint>
  <link name="link1">
    <inertial><origin xyz="0.00022 0.02951 -0.0124" rpy="0 0 0"/><mass value="2.3814"/>
      <inertia ixx="0.0058562" ixy="-1.79e-05" ixz="3.55e-06" iyy="0.0050316" iyz="-0.000888336" izz="0.00353665"/></inertial>
    <visual><origin xyz="0 0 -0.06" rpy="0 0 0"/><geometry><cylinder radius="0.05" length="0.12"/></geometry></visual>
    <collision><origin xyz="0 0 -0.06" rpy="0 0 0"/><geometry><cylinder radius="0.05" length="0.12"/></geometry></collision>
  </link>
  <joint name="joint2" type="revolute">
    <parent link="link1"/><child link="link2"/>
    <origin xyz="0 0 0" rpy="-1.5708 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.059" upper="2.0944" effort="50" velocity="3.14"/>
  </joint>
  <link name="link2">
    <inertial><origin xyz="0.03881 -0.22783 0.03496" rpy="0 0 0"/><mass value="2.2675"/>
      <inertia ixx="0.0283158" ixy="0.005" ixz="0.00066546" iyy="0.0058" iyz="-0.0045741" izz="0.0273447"/></inertial>
    <visual><origin xyz="0.027 -0.142 0" rpy="1.5708 0 0.1866"/><geometry><cylinder radius="0.045" length="0.29"/></geometry></visual>
    <collision><origin xyz="0.027 -0.142 0" rpy="1.5708 0 0.1866"/><geometry><cylinder radius="0.045" length="0.29"/></geometry></collision>
  </link>
  <joint name="joint3" type="revolute">
    <parent link="link2"/><child link="link3"/>
    <origin xyz="0.0535 -0.2845 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.927" upper="0.19198" effort="32" velocity="3.14"/>
  </joint>
  <link name="link3">
    <inertial><origin xyz="0.07041 0.11631 0.0107" rpy="0 0 0"/><mass value="1.875"/>
      <inertia ixx="0.0063483" ixy="-0.0015397" ixz="0.00096858" iyy="0.00379758" iyz="0.00186567" izz="0.00595768"/></inertial>
    <visual><origin xyz="0.039 0.171 0" rpy="1.5708 0 -0.2228"/><geometry><cylinder radius="0.04" length="0.35"/></geometry></visual>
    <collision><origin xyz="0.039 0.171 0" rpy="1.5708 0 -0.2228"/><geometry><cylinder radius="0.04" length="0.35"/></geometry></collision>
  </link>
  <joint name="joint4" type="revolute">
    <parent link="link3"/><child link="link4"/>
    <origin xyz="0.0775 0.3425 0" rpy="-1.5708 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.28318" upper="6.28318" effort="32" velocity="3.14"/>
  </joint>
  <link name="link4">
    <inertial><origin xyz="-0.00018 0.01798 -0.02291" rpy="0 0 0"/><mass value="1.3192"/>
      <inertia ixx="0.004896" ixy="-6.925e-06" ixz="-1.418e-05" iyy="0.00445694" iyz="-0.00023186" izz="0.00134332"/></inertial>
    <visual><origin xyz="0 0 -0.05" rpy="0 0 0"/><geometry><cylinder radius="0.04" length="0.1"/></geometry></visual>
    <collision><origin xyz="0 0 -0.05" rpy="0 0 0"/><geometry><cylinder radius="0.04" length="0.1"/></geometry></collision>
  </link>
  <joint name="joint5" type="revolute">
    <parent link="link4"/><child link="link5"/>
    <origin xyz="0 0 0" rpy="1.5708 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1.69297" upper="3.14159" effort="32" velocity="3.14"/>
  </joint>
  <link name="link5">
    <inertial><origin xyz="0.0651 0.03096 0.00315" rpy="0 0 0"/><mass value="1.33854"/>
      <inertia ixx="0.00146378" ixy="-0.000450624" ixz="0.000284306" iyy="0.00184192" iyz="0.000130866" izz="0.00233352"/></inertial>
    <visual><origin xyz="0.038 0.048 0" rpy="1.5708 0 -0.665"/><geometry><cylinder radius="0.035" length="0.12"/></geometry></visual>
    <collision><origin xyz="0.038 0.048 0" rpy="1.5708 0 -0.665"/><geometry><cylinder radius="0.035" length="0.12"/></geometry></collision>
  </link>
  <joint name="joint6" type="revolute">
    <parent link="link5"/><child link="link6"/>
    <origin xyz="0.076 0.097 0" rpy="-1.5708 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-6.28318" upper="6.28318" effort="20" velocity="3.14"/>
  </joint>
  <link name="link6">
    <inertial><origin xyz="0 -0.00677 -0.01098" rpy="0 0 0"/><mass value="0.17"/>
      <inertia ixx="9.3e-05" ixy="0" ixz="0" iyy="5.87e-05" iyz="-3.6e-06" izz="0.000132"/></inertial>
    <visual><origin xyz="0 0 -0.01" rpy="0 0 0"/><geometry><cylinder radius="0.035" length="0.02"/></geometry></visual>
    <collision><origin xyz="0 0 -0.01" rpy="0 0 0"/><geometry><cylinder radius="0.035" length="0.02"/></geometry></collision>
  </link>
  <joint name="tool_mount" type="fixed">
    <parent link="link6"/><child link="tool"/><origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <link name="tool">
    <inertial><origin xyz="0 0 0.01" rpy="0 0 0"/><mass value="0.028"/>
      <inertia ixx="1e-06" ixy="0" ixz="0" iyy="1e-06" iyz="0" izz="1e-06"/></inertial>
  </link>
</robot>
