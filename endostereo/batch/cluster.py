"""Starting or joining the Ray cluster a batch runs on, and what each case asks of it."""
from __future__ import annotations

import contextlib
import logging
import os
from dataclasses import dataclass
from typing import Iterator

from endostereo.errors import InputError

log = logging.getLogger(__name__)

#: A new Ray instance on this machine (Ray's own name for it): ``--ray local``, or ``--ray`` alone
#: when RAY_ADDRESS is unset.
LOCAL = "local"


@dataclass(frozen=True)
class ClusterInfo:
    """The cluster a batch runs on: ``address`` as given (``local`` for one started here,
    ``existing`` for a Ray this process had initialised before), its node count and total CPUs /
    GPUs, and whether this process started it (and shuts it down)."""

    address: str
    nodes: int
    cpus: float
    gpus: float
    started_here: bool

    def to_dict(self) -> dict:
        return {"address": self.address, "nodes": self.nodes, "cpus": self.cpus, "gpus": self.gpus,
                "started_here": self.started_here}


def _import_ray():
    try:
        import ray
    except ImportError:
        raise InputError("batch reconstruction needs Ray: pip install 'endostereo[batch]'") from None
    return ray


def _loopback_only(ray) -> None:
    """Make a Ray started here bind and talk on 127.0.0.1 only.

    By default Ray picks the address of the machine's outward interface for its own servers, so
    even a single-machine instance sends its internal traffic to that address. Ray's switch for
    its single-machine mode (meant for macOS and Windows) keeps everything on loopback: set in
    the environment for the processes Ray starts and in its constants for this one.
    """
    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    ray._private.ray_constants.ENABLE_RAY_CLUSTER = False


@contextlib.contextmanager
def connect(address: str | None = None, num_cpus: int | None = None, num_gpus: int | None = None) -> Iterator[ClusterInfo]:
    """Use Ray for the duration of the ``with`` block.

    Args:
        address: None: the cluster ``RAY_ADDRESS`` names if it is set, else as ``"local"``;
            ``"local"``: start Ray on this machine; ``"auto"``: the cluster ``ray start`` made on this machine;
            ``"HOST:PORT"``: a cluster's head node; ``"ray://HOST:10001"``: Ray Client.
        num_cpus, num_gpus: a local instance's size (default: all of this machine's).
    Yields:
        The cluster's description. A Ray already initialised in this process (a test, a notebook)
        is used as it is and left running; one started here is shut down at the end, with its
        processes.
    """
    ray = _import_ray()
    if ray.is_initialized():
        yield describe(ray, "existing", started_here=False)
        return
    # Ray asks on first start whether it may send usage statistics; a batch must not wait for that.
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if address is None:
        address = os.environ.get("RAY_ADDRESS") or LOCAL
    local = address == LOCAL
    common = {"log_to_driver": False, "configure_logging": True, "logging_level": logging.WARNING}
    try:
        if local:
            _loopback_only(ray)
            ray.init(address=LOCAL, num_cpus=num_cpus or os.cpu_count(), num_gpus=num_gpus,
                     include_dashboard=False, **common)
        else:
            if num_cpus is not None or num_gpus is not None:
                raise InputError("--num-cpus / --num-gpus size a local Ray instance; a cluster has its own size")
            ray.init(address=address, **common)
    except ConnectionError as exc:
        raise InputError(f"cannot reach the Ray cluster at {address}: {exc} (a cluster with token "
                         "authentication needs RAY_AUTH_MODE=token and its token, see docs/batch.md)") from None
    try:
        yield describe(ray, address, started_here=local)
    finally:
        ray.shutdown()


def describe(ray, address: str, started_here: bool) -> ClusterInfo:
    resources = ray.cluster_resources()
    nodes = sum(1 for node in ray.nodes() if node.get("Alive"))
    return ClusterInfo(address, nodes, float(resources.get("CPU", 0.0)), float(resources.get("GPU", 0.0)),
                       started_here)


def gpus_per_case(requested: float | None, cluster: ClusterInfo, device: str) -> float:
    """GPUs each case asks for: ``requested`` if given, else 1 when the cluster has GPUs and the
    settings may use one (``--device`` auto or cuda), else 0."""
    if requested is not None:
        if requested < 0:
            raise InputError(f"--gpus-per-case must be >= 0, got {requested}")
        if requested > 0 and cluster.gpus == 0:
            raise InputError(f"--gpus-per-case {requested:g}: the Ray cluster has no GPU")
        return float(requested)
    if device == "cpu" or cluster.gpus == 0:
        return 0.0
    return 1.0


def fits(ray, resources: dict[str, float]) -> bool:
    """Whether some live node of the cluster has at least ``resources`` (``{"CPU": n, "GPU": m}``)."""
    return any(all(node.get("Resources", {}).get(kind, 0.0) >= amount for kind, amount in resources.items() if amount > 0)
               for node in ray.nodes() if node.get("Alive"))
