# Controller node (swarmdiff-controller): one per robot in its namespace (robots: [])
# or many robots in one process. Each line: default, then the parameter's description.
/**:
  ros__parameters:
    robots: []  # robots hosted by this node; empty: the node's namespace
    swarm: []  # every robot, in /swarm/poses order; empty: robots
    robot_model: "wheeltec_r550"  # robot model (params/robots/)
    mocap_topic: "/vrpn_mocap/{robot}/pose"  # pose topic pattern, {robot} is replaced
    rate: 20.0  # control rate [Hz]: cmd_vel and the safety checks
    mpc_dt: 0.1  # MPC prediction step and solve period [s] (the batch simulator's control period); commands held between solves
    horizon: 12  # MPC prediction steps
    pose_timeout: 0.3  # a pose older than this [s] means zero velocity
    neighbours_timeout: 0.5  # /swarm/poses older than this [s] (neighbours unknown) means zero velocity
    arrival_tolerance: 0.1  # distance [m] to the last reference point that counts as arrived once the reference has ended
    safety_margin: 0.05  # added to the robot radius for ORCA and obstacles [m]
    wake_range: 1.5  # an arrived robot holds its goal actively while a moving neighbour is this close [m]
