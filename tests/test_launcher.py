"""Built-in launcher (ROS-free): descriptions, substitutions, supervision, clean shutdown;
and the parameter files agree with the parameters the nodes declare."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from swarmdiff_planner.launcher import (
    Launcher,
    LaunchError,
    load_launch,
    parse_overrides,
)

PARAMS = Path(__file__).resolve().parents[1] / "params"


def test_sim_description_substitutes_typed_arguments() -> None:
    desc = load_launch(PARAMS / "launch" / "sim.yaml",
                       parse_overrides(["robots:=[a, b]", "rate:=0.5", "bag:=/tmp/x.mcap"]))
    names = [p.name for p in desc.processes]
    assert names == ["recorder", "fake_mocap", "planner", "controller"]
    mocap = desc.processes[1]
    assert mocap.parameters[0] == (PARAMS / "launch" / "../fake_mocap.yaml")
    assert mocap.parameters[1]["robots"] == ["a", "b"] and mocap.parameters[1]["rate_factor"] == 0.5
    assert desc.processes[0].command == ["swarmdiff", "record", "-o", "/tmp/x.mcap"]
    argv = Launcher(desc).argv(desc.processes[2])
    assert argv[0].endswith("swarmdiff-planner")
    assert argv[1:4] == ["--ros-args", "-r", "__node:=planner"] and argv.count("--params-file") == 2
    without_bag = load_launch(PARAMS / "launch" / "sim.yaml")
    assert "recorder" not in [p.name for p in without_bag.processes]
    with pytest.raises(LaunchError, match="no argument 'nope'"):
        load_launch(PARAMS / "launch" / "sim.yaml", {"nope": 1})


def test_every_launch_description_loads() -> None:
    for path in sorted((PARAMS / "launch").glob("*.yaml")):
        desc = load_launch(path)
        for spec in desc.processes:
            for p in spec.parameters or []:
                assert isinstance(p, dict) or p.is_file(), (path, p)


def _script(tmp_path: Path, name: str, body: str) -> Path:
    path = tmp_path / name
    path.write_text(f"#!{sys.executable}\n{body}")
    path.chmod(0o755)
    return path


def test_supervision_and_shutdown_order(tmp_path: Path) -> None:
    log = tmp_path / "order.txt"
    polite = _script(tmp_path, "polite", (
        "import signal, sys, time\n"
        "def stop(*_):\n"
        f"    open({str(log)!r}, 'a').write(sys.argv[1] + '\\n'); sys.exit(0)\n"
        "signal.signal(signal.SIGINT, stop)\n"
        f"open({str(tmp_path)!r} + '/ready_' + sys.argv[1], 'w')\n"
        "while True: time.sleep(0.01)\n"))
    stubborn = _script(tmp_path, "stubborn", (
        "import signal, time\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n"
        f"open({str(tmp_path)!r} + '/ready_stubborn', 'w')\n"
        "while True: time.sleep(0.01)\n"))
    desc_path = tmp_path / "launch.yaml"
    desc_path.write_text(yaml.safe_dump({"processes": [
        {"name": "first", "command": [str(polite), "first"]},
        {"name": "second", "command": [str(polite), "second"]},
        {"name": "stubborn", "command": [str(stubborn)]},
    ]}))
    launcher = Launcher(load_launch(desc_path), log_dir=tmp_path / "logs")
    launcher.start()
    deadline = time.monotonic() + 30.0  # until every child has its signal handler
    while len(list(tmp_path.glob("ready_*"))) < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert launcher.failed() == ""
    codes = launcher.shutdown(grace_s=2.0, term_s=2.0)
    assert codes == {"first": 0, "second": 0, "stubborn": -signal.SIGTERM}
    assert log.read_text().split() == ["second", "first"]  # reverse start order


def test_required_process_exit_is_reported(tmp_path: Path) -> None:
    desc_path = tmp_path / "launch.yaml"
    desc_path.write_text(yaml.safe_dump({"processes": [
        {"name": "quits", "command": [sys.executable, "-c", "raise SystemExit(3)"]}]}))
    launcher = Launcher(load_launch(desc_path), log_dir=tmp_path / "logs")
    launcher.start()
    assert launcher.wait(poll_s=0.05) == "quits exited with status 3"
    launcher.shutdown()


def test_children_end_when_the_launcher_is_killed(tmp_path: Path) -> None:
    if not sys.platform.startswith("linux"):
        pytest.skip("PR_SET_PDEATHSIG is Linux only")
    child = _script(tmp_path, "child", (
        "import os, time\n"
        f"open({str(tmp_path)!r} + '/pid', 'w').write(str(os.getpid()))\n"
        "while True: time.sleep(0.01)\n"))
    desc_path = tmp_path / "launch.yaml"
    desc_path.write_text(yaml.safe_dump({"processes": [{"name": "child",
                                                        "command": [str(child)]}]}))
    launcher = subprocess.Popen([sys.executable, "-c", (
        "import sys, time\n"
        "from pathlib import Path\n"
        "from swarmdiff_planner.launcher import Launcher, load_launch\n"
        "Launcher(load_launch(Path(sys.argv[1]))).start()\n"
        "time.sleep(600)\n"), str(desc_path)])
    pid_file = tmp_path / "pid"
    assert _until(lambda: pid_file.exists() and pid_file.read_text(), 30.0), "no child"
    child_pid = int(pid_file.read_text())
    launcher.kill()  # SIGKILL: no shutdown() runs
    launcher.wait()

    def gone() -> bool:
        try:
            os.kill(child_pid, 0)
        except ProcessLookupError:
            return True
        return Path(f"/proc/{child_pid}/status").read_text().count("State:\tZ") == 1

    assert _until(gone, 10.0), "the child outlived its killed launcher"


def _until(condition, wall_s: float) -> bool:
    deadline = time.monotonic() + wall_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.02)
    return condition()


def test_parameter_files_match_declared_parameters() -> None:
    pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")
    from swarmdiff_controller.controller_node import ControllerParameters
    from swarmdiff_controller.fake_mocap_node import FakeMocapParameters
    from swarmdiff_msgs_py.nodes import ros_parameters
    from swarmdiff_planner.planner_node import PlannerParameters

    for name, cls in (("planner", PlannerParameters), ("controller", ControllerParameters),
                      ("fake_mocap", FakeMocapParameters)):
        data = yaml.safe_load((PARAMS / f"{name}.yaml").read_text())["/**"]["ros__parameters"]
        assert data == ros_parameters(cls), name
        assert all(f.metadata["description"] for f in dataclasses.fields(cls))
