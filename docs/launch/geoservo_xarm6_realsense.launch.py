"""xArm6 + RealSense + geoservo (ROS 2 launch file). NOT TRIED ON HARDWARE.

    ros2 launch docs/launch/geoservo_xarm6_realsense.launch.py \
        robot_ip:=<xarm-ip> target:=/abs/path/target.npz

Starts xarm_ros2's MoveIt Servo for the real xArm6 (node ``servo_server``, commands in
``link_base``), the RealSense depth stream at 640x480 and ``geoservo ros`` publishing
base-frame twists to MoveIt Servo. Needs xarm_ros2, realsense2_camera and geoservo
(``geoservo`` on PATH) in the same ROS 2 environment. See docs/ros.md.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess, IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.substitutions import FindPackageShare


def generate_launch_description() -> LaunchDescription:
    robot_ip = LaunchConfiguration("robot_ip")
    target = LaunchConfiguration("target")
    mode = LaunchConfiguration("mode")
    arm = IncludeLaunchDescription(
        PythonLaunchDescriptionSource(
            PathJoinSubstitution(
                [FindPackageShare("xarm_moveit_servo"), "launch", "xarm_moveit_servo_realmove.launch.py"]
            )
        ),
        launch_arguments={"robot_ip": robot_ip, "dof": "6"}.items(),
    )
    camera = IncludeLaunchDescription(
        PythonLaunchDescriptionSource(
            PathJoinSubstitution([FindPackageShare("realsense2_camera"), "launch", "rs_launch.py"])
        ),
        launch_arguments={"depth_module.depth_profile": "640x480x30", "enable_color": "false"}.items(),
    )
    servo = ExecuteProcess(
        cmd=[
            "geoservo",
            "ros",
            "--target",
            target,
            "--ros-args",
            "-p",
            "twist_topic:=/servo_server/delta_twist_cmds",
            "-p",
            "twist_frame:=base",
            "-p",
            "base_frame_id:=link_base",
            "-p",
            "flange_frame_id:=link_eef",
            "-p",
            "depth_topic:=/camera/camera/depth/image_rect_raw",
            "-p",
            "camera_info_topic:=/camera/camera/depth/camera_info",
            "-p",
            ["controller.mode:=", mode],
        ],
        output="screen",
    )
    return LaunchDescription(
        [
            DeclareLaunchArgument("robot_ip", description="xArm control box address"),
            DeclareLaunchArgument("target", description="target file written by geoservo teach"),
            DeclareLaunchArgument("mode", default_value="hybrid", description="pose, hybrid or image"),
            arm,
            camera,
            servo,
        ]
    )
