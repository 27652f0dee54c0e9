"""swarmdiff_msgs_py: the wire contract of the ground station (design.md section 4).

`messages`: typed views (dataclasses over numpy) of every message and their lossless
conversion to and from the standard ROS 2 messages; `topics`: topic names, types and QoS
profiles; `schema`: MCAP `ros2msg` schema text of installed message types. Imports without
ROS: message modules and rclpy are imported only when a conversion runs.
"""
