# One real robot (`swarmdiff launch params/launch/robot.yaml robot:=r550_03`), on the
# robot's own computer, same ROS_DOMAIN_ID as the ground station: its controller (in the
# namespace /<robot>, publishing /<robot>/cmd_vel) and, with driver:=true, the Wheeltec
# driver `turn_on_wheeltec_robot` (system ROS 2). The driver must take its Twist from
# /<robot>/cmd_vel: run it in the robot's namespace or remap cmd_vel (see docs/ros.md).
arguments:
  robot: r550_01
  swarm: [r550_01, r550_02, r550_03, r550_04, r550_05, r550_06, r550_07, r550_08, r550_09,
          r550_10]                     # the planner's robots, in /swarm/poses order
  model: wheeltec_r550
  driver: false
  driver_command: [ros2, launch, turn_on_wheeltec_robot, turn_on_wheeltec_robot.launch.py]
processes:
  - name: wheeltec_driver
    command: $(arg driver_command)
    if: $(arg driver)
  - name: controller
    command: [swarmdiff-controller]
    namespace: /$(arg robot)
    parameters:
      - ../controller.yaml
      - {swarm: $(arg swarm), robot_model: $(arg model)}
