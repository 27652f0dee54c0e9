# Wheeltec R550 Ackermann robot (ROS education chassis) as used in the paper's lab runs.
# Values follow the vendor's published chassis class and the paper's safety margins;
# every number is TO BE MEASURED on the real robot before trusting the controller limits.
name: wheeltec_r550
kind: ackermann
radius: 0.25          # m, footprint circle (paper: d_rob and d_obs stay above 0.25 m)  [to be measured]
wheelbase: 0.36       # m, front-to-rear axle                                          [to be measured]
max_speed: 1.0        # m/s, firmware limit; lab runs use less                         [to be measured]
max_accel: 1.0        # m/s^2                                                          [to be measured]
max_steer: 0.5        # rad at the virtual centre wheel (~29 deg)                      [to be measured]
max_steer_rate: 2.0   # rad/s, servo slew rate                                         [to be measured]
