# The paper's simulation robot: a 0.2 m disc, unicycle kinematics (turns in place).
name: point
kind: point
radius: 0.2          # m (paper, Section V)
max_speed: 2.0       # m/s
max_accel: 2.0       # m/s^2
max_yaw_rate: 3.0    # rad/s
