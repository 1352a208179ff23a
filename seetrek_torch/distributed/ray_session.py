"""The Ray session of a run: the caller's, a cluster's (``ray_address``, ``$RAY_ADDRESS``) or a local one on loopback."""

from __future__ import annotations

import contextlib
import os
import sys
import warnings
from typing import Any, Iterator, Optional

from ..errors import ConfigError, MissingDependencyError

__all__ = ["RAY_LOOPBACK", "RAY_CLUSTER_ENV", "import_ray", "keep_ray_on_loopback", "start_local_ray", "open_session"]

RAY_LOOPBACK = "127.0.0.1"
# "0": Ray takes loopback as this node's address; on (Linux's default) it takes the machine's network address and
# rewrites a loopback node address it is given into that one. Ray reads it once, when ray is first imported.
RAY_CLUSTER_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def import_ray():
    """The ``ray`` module, or a MissingDependencyError that says what to install."""
    try:
        import ray
    except ImportError as error:
        raise MissingDependencyError(f"engine='ray' needs Ray: pip install 'seetrek_torch[ray]' ({error})") from error
    return ray


def start_local_ray(**options: Any) -> None:
    """Start a Ray instance of this process's own on this machine, with every address on loopback (127.0.0.1).

    What ``preprocess(engine="ray")`` starts when no cluster is named (no ``ray_address``, no ``$RAY_ADDRESS``);
    the tests and benchmarks start theirs with it too. Ray would otherwise listen on the machine's network
    address, even when given ``_node_ip_address="127.0.0.1"`` (it rewrites loopback to that address), unless
    ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, which Ray reads once, when ``ray`` is first imported. So this sets
    the variable in ``os.environ`` when Ray is not imported yet: Ray's own processes inherit it, and so does the
    rest of this process, which therefore should not join a multi-node cluster as a driver afterwards. If Ray was
    imported before without it, Ray starts on the machine's address and a warning says so.

    Args:
        options: for ``ray.init``, e.g. ``num_cpus=2``.
    """
    fixed = sorted({"address", "_node_ip_address"} & set(options))
    if fixed:
        raise ConfigError(f"start_local_ray: {fixed} cannot be given: it starts a local Ray on {RAY_LOOPBACK}; "
                          "to join a cluster, pass preprocess(ray_address=...) or call ray.init yourself")
    keep_ray_on_loopback()
    ray = import_ray()
    ray.init(**{"include_dashboard": False, "logging_level": "WARNING", **options},
             address="local", _node_ip_address=RAY_LOOPBACK)
    node = ray.util.get_node_ip_address()
    if node != RAY_LOOPBACK:
        warnings.warn(f"Ray was imported before {RAY_CLUSTER_ENV}=0 was set: the local Ray listens on {node}, not "
                      f"{RAY_LOOPBACK}; set the variable before importing ray", stacklevel=2)


def keep_ray_on_loopback() -> None:
    """Set ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` in ``os.environ`` if Ray is not imported yet (Ray reads it once,
    at its import; with it, 127.0.0.1 stays the address of the processes Ray starts)."""
    if "ray" not in sys.modules:
        os.environ[RAY_CLUSTER_ENV] = "0"


@contextlib.contextmanager
def open_session(address: Optional[str]) -> Iterator[Any]:
    """``ray`` with a session open for the run: the caller's as it is, else one connected to ``address`` (else
    ``$RAY_ADDRESS``), else a local one (:func:`start_local_ray`); a session opened here is shut down after."""
    # before Ray is imported no session can exist, and a local start has to import Ray itself (start_local_ray)
    started = "ray" not in sys.modules or not import_ray().is_initialized()
    if started and address is None and not os.environ.get("RAY_ADDRESS"):
        start_local_ray()
    elif started:
        import_ray().init(address=address, include_dashboard=False, logging_level="WARNING")
    ray = import_ray()
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()
