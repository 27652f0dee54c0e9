# Fake mocap node (swarmdiff-fake-mocap): poses exactly as vrpn_mocap publishes them.
# Each line: default, then the parameter's description.
/**:
  ros__parameters:
    robots: []  # robot names, in the order of the start positions
    scenario: ""  # scenario YAML whose start positions and robot model to use
    initial_poses: []  # x [m], y [m], yaw [rad] per robot; overrides the scenario's starts
    initial_yaw: [0.0]  # yaw [rad] at the scenario's starts: one value for all robots or one per robot
    robot_model: ""  # robot model (params/robots/); empty: the scenario's
    mocap_topic: "/vrpn_mocap/{robot}/pose"  # pose topic pattern, {robot} is replaced
    frame_id: "world"  # frame of the poses
    rate: 100.0  # pose rate and integration rate [Hz]
    position_noise: 0.0  # standard deviation of the position noise [m]
    yaw_noise: 0.0  # standard deviation of the yaw noise [rad]
    dropout: 0.0  # probability that a pose is not sent
    latency: 0.0  # delay [s] between measuring and sending a pose
    rate_factor: 1.0  # simulated seconds per real second (with use_sim_time)
    seed: 0  # seed of the noise and dropout
