"""A Ray cluster of several nodes on this machine, all on loopback, for the tests and benchmarks that need nodes.

Each node is a ``ray start ... --block`` process in a process group of its own (``--head`` for the first,
``--address`` for the others), holding its raylet, its agents and its workers, so that removing a node is
killing its group: what a preempted machine or an OOM-killed raylet does to a real cluster. Nothing is
stopped by ``ray stop``, which would stop every Ray on the machine, other users' too.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Mapping, Optional, Sequence

from ..errors import SeeTrekError
from .ray_session import RAY_CLUSTER_ENV, RAY_LOOPBACK, keep_ray_on_loopback

__all__ = ["LocalRayCluster"]

_STARTED = "Ray runtime started."
# `ray start`, except that it joins a cluster while RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0, the setting that keeps a
# node on loopback: with it `ray start --address` refuses to start, a check of the command line's own; the
# command line alone sees the setting off, Ray's processes keep it (and 127.0.0.1 as their address)
_RAY_START = """
import sys, types
import ray._private.ray_constants as constants
from ray.scripts import scripts
scripts.ray_constants = types.SimpleNamespace(**{**vars(constants), "ENABLE_RAY_CLUSTER": True})
sys.argv[0] = "ray"
sys.exit(scripts.main())
"""


def _live_processes() -> list[tuple[int, int, int]]:
    """(pid, parent pid, session id) of every process not yet a zombie (from /proc; none where there is none)."""
    found = []
    for entry in Path("/proc").glob("[0-9]*/stat"):
        try:
            # the name, in parentheses, may hold spaces: the fields after it are split
            state, parent, _group, session = entry.read_text().rsplit(")", 1)[1].split()[:4]
        except (OSError, ValueError):
            continue
        if state not in "ZX":
            found.append((int(entry.parent.name), int(parent), int(session)))
    return found


def _processes_of(leader: int) -> list[int]:
    """The live processes of the session ``leader`` started, and every process below it (an orphan of the
    session lands under init but keeps the session; a process that made a session of its own stays below)."""
    processes = _live_processes()
    children: dict[int, list[int]] = {}
    for pid, parent, _session in processes:
        children.setdefault(parent, []).append(pid)
    found = {pid for pid, _parent, session in processes if session == leader}
    stack = [leader, *found]
    while stack:
        for child in children.get(stack.pop(), []):
            if child not in found:
                found.add(child)
                stack.append(child)
    return sorted(found)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind((RAY_LOOPBACK, 0))
        return probe.getsockname()[1]


class LocalRayCluster:
    """Ray nodes on 127.0.0.1: a head and more nodes, each with its own CPUs and node id.

    Use as a context manager (or :meth:`start` and :meth:`stop`); ``address`` is what
    ``preprocess(ray_address=...)`` and ``ray.init(address=...)`` take. A driver joins on loopback only with
    ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` set before it imports Ray (else Ray rewrites 127.0.0.1 into the
    machine's address), so this sets it in ``os.environ`` too when Ray is not imported yet.

    Args:
        cpus: the CPUs of each node, the head's first.
        env: more environment for the nodes' processes, e.g. ``RAY_health_check_period_ms`` for the head's
            GCS to notice a dead node sooner.
        timeout: seconds a node may take to start.
    """

    def __init__(self, cpus: Sequence[int] = (1, 1), env: Optional[Mapping[str, str]] = None,
                 timeout: float = 120.0) -> None:
        keep_ray_on_loopback()
        self.cpus, self.timeout = list(cpus), timeout
        self.env = {**os.environ, RAY_CLUSTER_ENV: "0", **(env or {})}
        self.env.pop("RAY_ADDRESS", None)
        self.address = f"{RAY_LOOPBACK}:{_free_port()}"
        self._logs = Path(tempfile.mkdtemp(prefix="seetrek-ray-cluster-"))
        self.nodes: list[subprocess.Popen] = []

    def __enter__(self) -> "LocalRayCluster":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> "LocalRayCluster":
        """Start every node of ``cpus``, the head first; each has joined when this returns."""
        try:
            for cpus in self.cpus[len(self.nodes):]:
                self.add_node(cpus)
        except BaseException:
            self.stop()
            raise
        return self

    def add_node(self, cpus: int) -> int:
        """Start one more node (the head if there is none yet); returns its index in ``nodes``."""
        role = (["--head", "--port", self.address.rsplit(":", 1)[1], "--include-dashboard", "false",
                 "--dashboard-port", str(_free_port())] if not self.nodes else ["--address", self.address])
        log = self._logs / f"node{len(self.nodes)}.log"
        with open(log, "wb") as out:
            node = subprocess.Popen([sys.executable, "-c", _RAY_START, "start", "--block", *role,
                                     "--node-ip-address", RAY_LOOPBACK, "--num-cpus", str(cpus),
                                     "--dashboard-agent-listen-port", str(_free_port()), "--disable-usage-stats"],
                                    env=self.env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
        self.nodes.append(node)
        deadline = time.monotonic() + self.timeout
        while _STARTED not in log.read_text(errors="replace"):
            if node.poll() is not None or time.monotonic() > deadline:
                self.remove_node(len(self.nodes) - 1)
                raise SeeTrekError(f"a Ray node did not start (exit code {node.poll()}): "
                                   f"{log.read_text(errors='replace')[-2000:]}")
            time.sleep(0.1)
        return len(self.nodes) - 1

    def remove_node(self, index: int) -> None:
        """Kill node ``index`` and every process of it at once, as a lost machine: SIGKILL to each process of its
        session and below it (Ray's workers have process groups of their own), again until none is left, since
        a process may have been forked while the others died."""
        node = self.nodes[index]
        deadline = time.monotonic() + self.timeout
        while pids := _processes_of(node.pid):
            if time.monotonic() > deadline:
                raise SeeTrekError(f"processes {pids} of Ray node {index} outlived SIGKILL for {self.timeout:.0f} s")
            for pid in pids:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            time.sleep(0.05)
        node.wait()

    def stop(self) -> None:
        """Kill every node, the head last."""
        for index in reversed(range(len(self.nodes))):
            self.remove_node(index)
