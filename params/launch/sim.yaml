# Simulation on the real robots' topics (`swarmdiff sim SCENARIO`, or `swarmdiff launch` with
# the arguments given): fake mocap (the clock: simulated time at `rate` x real time), the
# planner, every robot's controller in one process, and the recorder (if `bag` is set).
# `swarmdiff sim` fills in scenario, robots (robot_01 ... from the scenario), model, rate, bag
# and the fake mocap's faults: dropout (probability of not sending a pose), noise and
# yaw_noise (standard deviations, m and rad), latency (s), and the seed of those and of
# the planner's GMM fits and sampler.
arguments:
  scenario: ../scenarios/maze_10.yaml
  robots: [robot_01, robot_02, robot_03, robot_04, robot_05, robot_06, robot_07, robot_08,
           robot_09, robot_10]
  model: wheeltec_r550
  rate: 1.0
  bag: ""
  dropout: 0.0
  noise: 0.0
  yaw_noise: 0.0
  latency: 0.0
  seed: 0
processes:
  - name: recorder          # first up, last down: it sees everything
    command: [swarmdiff, record, -o, $(arg bag)]
    parameters: [{use_sim_time: true}]
    if: $(arg bag)
  - name: fake_mocap
    command: [swarmdiff-fake-mocap]
    parameters:
      - ../fake_mocap.yaml
      - {robots: $(arg robots), scenario: $(arg scenario), rate_factor: $(arg rate),
         dropout: $(arg dropout), position_noise: $(arg noise),
         yaw_noise: $(arg yaw_noise), latency: $(arg latency), seed: $(arg seed),
         use_sim_time: true}
  - name: planner
    command: [swarmdiff-planner]
    parameters:
      - ../planner.yaml
      # One sampler thread: the fake mocap and the controllers share this machine's cores,
      # and two torch threads beside one busy process plan 3 x slower than one.
      - {robots: $(arg robots), scenario: $(arg scenario), use_sim_time: true,
         sampler_threads: 1, seed: $(arg seed)}
  - name: controller
    command: [swarmdiff-controller]
    parameters:
      - ../controller.yaml
      - {robots: $(arg robots), robot_model: $(arg model), use_sim_time: true}
