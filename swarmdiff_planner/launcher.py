"""The built-in launcher: launch descriptions in YAML (params/launch/), started as supervised
subprocesses. No launch_ros needed, and nothing here imports rclpy.

A launch description:

    arguments:                 # defaults of $(arg NAME); override with NAME:=VALUE (YAML)
      scenario: ../scenarios/maze_10.yaml
      robots: [robot_01, robot_02]
    processes:                 # started in this order, stopped in the reverse order
      - name: planner          # also the node name (__node remap) of a ROS node
        command: [swarmdiff-planner]
        parameters:            # present: a ROS node; files and inline mappings, later wins
          - $(dir)/../planner.yaml
          - {robots: $(arg robots), scenario: $(arg scenario)}
        namespace: /            # optional
        if: $(arg record)      # optional: skipped when empty, false, 0 or []
        required: true         # default: when it exits, everything is shut down

Substitutions: `$(arg NAME)` and `$(dir)` (the description's folder). A string that is
exactly one `$(arg NAME)` takes the argument's value with its type (a list stays a list);
relative paths in `parameters` are relative to the description's folder. Inline parameters
go to the node as a `/**: ros__parameters:` file. Shutdown: SIGINT to each process group,
then SIGTERM, then SIGKILL, each after a grace period.
"""

from __future__ import annotations

import ctypes
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

_ARG = re.compile(r"\$\((arg|dir)(?:\s+([A-Za-z_][A-Za-z0-9_]*))?\)")


class LaunchError(ValueError):
    """A launch description is malformed (one line: file, field, problem)."""


@dataclass
class ProcessSpec:
    """One process of a launch description, substitutions resolved."""

    name: str
    command: list[str]
    parameters: list[Path | dict] | None = None
    namespace: str = ""
    required: bool = True


@dataclass
class LaunchDescription:
    """The processes of a description, in start order."""

    source: Path
    processes: list[ProcessSpec] = field(default_factory=list)


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """`NAME:=VALUE` strings -> {NAME: YAML value}."""
    out = {}
    for item in items:
        name, sep, value = item.partition(":=")
        if not sep or not name:
            raise LaunchError(f"argument {item!r}: expected NAME:=VALUE")
        out[name] = yaml.safe_load(value) if value else ""
    return out


def load_launch(path: Path, overrides: dict[str, Any] | None = None) -> LaunchDescription:
    """Read a launch description and resolve its substitutions."""
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise LaunchError(f"{path}: cannot read ({exc.__class__.__name__})") from None
    if not isinstance(data, dict) or not isinstance(data.get("processes"), list):
        raise LaunchError(f"{path}: processes: must be a list")
    args = dict(data.get("arguments") or {})
    unknown = set(overrides or {}) - set(args)
    if unknown:
        raise LaunchError(f"{path}: arguments: no argument {sorted(unknown)[0]!r} "
                          f"(declared: {', '.join(args) or 'none'})")
    args.update(overrides or {})
    folder = path.resolve().parent

    def subst(value: Any, where: str) -> Any:
        if isinstance(value, list):
            return [subst(v, where) for v in value]
        if isinstance(value, dict):
            return {k: subst(v, f"{where}.{k}") for k, v in value.items()}
        if not isinstance(value, str):
            return value

        def one(match: re.Match) -> Any:
            kind, name = match.groups()
            if kind == "dir":
                return str(folder)
            if name not in args:
                raise LaunchError(f"{path}: {where}: unknown argument {name!r}")
            return args[name]

        whole = _ARG.fullmatch(value)
        if whole:
            return one(whole)
        return _ARG.sub(lambda m: str(one(m)), value)

    desc = LaunchDescription(path)
    for i, raw in enumerate(data["processes"]):
        where = f"processes[{i}]"
        if not isinstance(raw, dict) or "name" not in raw or "command" not in raw:
            raise LaunchError(f"{path}: {where}: needs name and command")
        if "if" in raw and not _truthy(subst(raw["if"], f"{where}.if")):
            continue
        command = [str(c) for c in subst(raw["command"], f"{where}.command")]
        params = None
        if "parameters" in raw:
            params = []
            for j, p in enumerate(subst(raw["parameters"], f"{where}.parameters")):
                if isinstance(p, dict):
                    params.append(p)
                elif isinstance(p, str):
                    params.append(folder / p if not Path(p).is_absolute() else Path(p))
                else:
                    raise LaunchError(f"{path}: {where}.parameters[{j}]: file or mapping")
        desc.processes.append(ProcessSpec(
            name=str(raw["name"]), command=command, parameters=params,
            namespace=str(subst(raw.get("namespace", ""), f"{where}.namespace") or ""),
            required=bool(raw.get("required", True))))
    return desc


def _truthy(value: Any) -> bool:
    if isinstance(value, str):
        return value.strip().lower() not in ("", "false", "0", "no", "off")
    return bool(value)


def resolve_executable(name: str) -> str:
    """An executable next to this interpreter (the venv's console scripts) or on PATH."""
    here = Path(sys.executable).parent
    found = shutil.which(name, path=os.pathsep.join([str(here), os.environ.get("PATH", "")]))
    if found is None:
        raise LaunchError(f"executable {name!r} not found (next to {sys.executable} or on PATH)")
    return found


class Launcher:
    """Starts a description's processes and supervises them.

    Args:
        description: what to run.
        log_dir: each process's stdout and stderr go to `<log_dir>/<name>.log`; None: to this
            process's own.
        env: extra environment variables for every process.
    """

    def __init__(self, description: LaunchDescription, log_dir: Path | None = None,
                 env: dict[str, str] | None = None) -> None:
        self.description = description
        self.log_dir = log_dir
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.running: list[tuple[ProcessSpec, subprocess.Popen]] = []
        self._tmp = tempfile.TemporaryDirectory(prefix="swarmdiff-launch-")

    def argv(self, spec: ProcessSpec) -> list[str]:
        """The full command line of a process (ROS arguments included)."""
        argv = [resolve_executable(spec.command[0]), *spec.command[1:]]
        if spec.parameters is None:
            return argv
        argv += ["--ros-args", "-r", f"__node:={spec.name}"]
        if spec.namespace:
            argv += ["-r", f"__ns:={spec.namespace}"]
        for k, p in enumerate(spec.parameters):
            if isinstance(p, dict):
                path = Path(self._tmp.name) / f"{spec.name}_{k}.yaml"
                path.write_text(yaml.safe_dump({"/**": {"ros__parameters": p}}))
                p = path
            elif not p.is_file():
                raise LaunchError(f"{self.description.source}: {spec.name}: no parameter "
                                  f"file {p}")
            argv += ["--params-file", str(p)]
        return argv

    def start(self) -> None:
        """Start every process, in order. Each gets SIGTERM if this process dies, even by
        SIGKILL (Linux), so a killed launcher leaves no nodes behind. Call it before this
        process starts threads (the children are forked with a `preexec_fn`)."""
        if self.log_dir is not None:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        for spec in self.description.processes:
            argv = self.argv(spec)
            out = (self.log_dir / f"{spec.name}.log").open("wb") if self.log_dir else None
            proc = subprocess.Popen(argv, env=self.env, stdout=out, stderr=subprocess.STDOUT
                                    if out else None, stdin=subprocess.DEVNULL,
                                    start_new_session=True,
                                    preexec_fn=_terminate_with(os.getpid()))
            if out is not None:
                out.close()
            self.running.append((spec, proc))

    def failed(self) -> str:
        """'' while every required process runs; else which one ended, with its status."""
        for spec, proc in self.running:
            code = proc.poll()
            if code is not None and spec.required:
                return f"{spec.name} exited with status {code}"
        return ""

    def wait(self, poll_s: float = 0.2) -> str:
        """Block until a required process ends (returns why) or SIGINT/SIGTERM ('')."""
        stop = {"signal": ""}

        def on_signal(signum: int, _frame: Any) -> None:
            stop["signal"] = signal.Signals(signum).name

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            while not stop["signal"]:
                why = self.failed()
                if why:
                    return why
                time.sleep(poll_s)
            return ""
        finally:
            for s, handler in old.items():
                signal.signal(s, handler)

    def shutdown(self, grace_s: float = 10.0, term_s: float = 5.0) -> dict[str, int]:
        """Stop everything in reverse start order: SIGINT, then SIGTERM after `grace_s`,
        SIGKILL after `term_s` more. Returns name -> exit status."""
        for sig, wait_s in ((signal.SIGINT, grace_s), (signal.SIGTERM, term_s),
                            (signal.SIGKILL, term_s)):
            alive = [(s, p) for s, p in reversed(self.running) if p.poll() is None]
            if not alive:
                break
            for _spec, proc in alive:
                try:
                    os.killpg(proc.pid, sig)
                except ProcessLookupError:
                    pass
                if sig == signal.SIGINT:  # one at a time: the recorder outlives the nodes
                    _wait(proc, wait_s)
            deadline = time.monotonic() + wait_s
            for _spec, proc in alive:
                _wait(proc, max(0.0, deadline - time.monotonic()))
        self._tmp.cleanup()
        return {spec.name: proc.returncode for spec, proc in self.running}


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _terminate_with(parent: int) -> Callable[[], None] | None:
    """A `preexec_fn` that makes the child get SIGTERM when `parent` dies (prctl
    PR_SET_PDEATHSIG; the standard library has no wrapper), or None off Linux."""
    if not sys.platform.startswith("linux"):
        return None

    def arm() -> None:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:  # the parent died before the prctl
            os._exit(1)

    return arm


def _wait(proc: subprocess.Popen, timeout: float) -> None:
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pass
