# Planner node (swarmdiff-planner). ros__parameters form; `/**` applies to the node
# whatever its name or namespace. Each line: default, then the parameter's description.
/**:
  ros__parameters:
    robots: []  # robot names; the order of /swarm/poses and of the goal
    mocap_topic: "/vrpn_mocap/{robot}/pose"  # pose topic pattern, {robot} is replaced
    scenario: ""  # scenario YAML: map, robot model and radius from it; empty: subscribe to /map and use robot_model
    robot_model: "wheeltec_r550"  # robot model (params/robots/) without a scenario
    radius: 0.0  # robot radius [m] without a scenario; 0: the model's
    method: "swarmdiff"  # macroscopic planner, one of swarmprm, swarmdiff, swarmdiff-a, swarmdiff-b
    seed: 0  # seed of the GMM fits and the sampler
    sampler_nodes: 3000  # swarmprm: roadmap nodes (Gaussians) per map
    sampler_neighbours: 12  # swarmprm: W2 nearest neighbours joined per node
    sampler_steps: 3  # swarmdiff*: DDIM denoising steps from pure noise
    sampler_prior: true  # swarmdiff*: pairs left unsafe by the samples from noise get a round from the geodesic prior (1 DDIM step(s) from abar 0.995) before the expert
    sampler_shorten: 40  # swarmdiff*: guided steps that shorten each pair's chosen trajectory, kept where they stay safe; 0: off
    sampler_compile: false  # swarmdiff*: sample through torch.compile: plans in about 0.6 x the time, after a compile of 20-60 s in a warm-up plan when the map arrives
    sampler_samples: 8  # swarmdiff*: trajectories sampled per component pair
    sampler_threads: 0  # swarmdiff*: torch CPU threads of the planning process; 0: every core it may run on
    speed_fraction: 0.8  # the swarm's mean paths are driven at this fraction of the robot's max speed
    pose_timeout: 0.3  # a pose older than this [s] is stale
    goal_wait: 10.0  # how long [s] a goal waits for every robot's pose
    start_delay: 1.0  # the references start this long [s] after publication
    poses_rate: 20.0  # rate [Hz] of /swarm/poses (the control rate)
    control_period: 0.1  # the controllers' mpc_dt [s]: robots in file are spaced so that they can follow at the planned speed
    frame_id: "world"  # frame of every published message
