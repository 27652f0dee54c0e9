# The ground station for the real robots (`swarmdiff launch params/launch/ground_station.yaml
# [NAME:=VALUE ...]`): the planner on the mocap poses, optionally the vrpn_mocap client
# (needs a system ROS 2 with vrpn_mocap) and the recorder. Each robot runs its own
# controller next to its Wheeltec driver: params/launch/robot.yaml. The topics are those of
# `swarmdiff sim`, so whatever works against the simulation works here.
arguments:
  robots: [r550_01, r550_02, r550_03, r550_04, r550_05, r550_06, r550_07, r550_08, r550_09,
           r550_10]
  scenario: ../scenarios/maze_10.yaml  # the map (published on /map); "" to take /map from a map server
  model: wheeltec_r550                 # robot model when the map comes from a map server
  mocap_server: ""                     # e.g. 192.168.1.100: start vrpn_mocap for it
  bag: ""                              # record every topic to this MCAP file
processes:
  - name: recorder
    command: [swarmdiff, record, -o, $(arg bag)]
    parameters: [{}]
    if: $(arg bag)
  - name: vrpn_mocap
    command: [ros2, launch, vrpn_mocap, client.launch.yaml, "server:=$(arg mocap_server)",
              "port:=3883"]
    if: $(arg mocap_server)
  - name: planner
    command: [swarmdiff-planner]
    parameters:
      - ../planner.yaml
      - {robots: $(arg robots), scenario: $(arg scenario), robot_model: $(arg model)}
