"""Ray clusters, for the engines that fan work out over one (sweeps, collection): where a run's
folder must live, and the ray import with its one-line error."""

from __future__ import annotations

import contextlib
import os
import socket
from collections.abc import Iterator
from pathlib import Path

from lfbl_data.errors import LfblError, first_line


class EngineMissing(LfblError):
    """The engine's package is not installed."""


def import_ray():
    """The ray package (with Tune), or the one-line error naming the extra to install."""
    try:
        import ray
        from ray import tune  # noqa: F401  (the sweeps need Tune; collection needs ray alone)
    except ImportError:
        raise EngineMissing(
            "--engine ray needs Ray, an optional extra: pip install 'lfbl[ray]' (or use --engine local)"
        ) from None
    return ray


class ClusterUnreachable(LfblError):
    """``RAY_ADDRESS`` names a cluster that does not answer."""


def unreachable(address: str, timeout: float = 5.0) -> str:
    """Why nothing listens at a ``host:port`` (or ``ray://host:port``) address ('' when something
    does, or the address is Ray's own ``auto``/``local``): Ray itself retries such an address for
    minutes."""
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        return ""
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as err:
        return first_line(err)
    return ""


def _unreachable_cluster(address: str, problem: str) -> ClusterUnreachable:
    return ClusterUnreachable(
        f"no Ray cluster answers at RAY_ADDRESS={address} ({problem}): start it (ray start --head) "
        "or unset RAY_ADDRESS to run on this machine alone"
    )


@contextlib.contextmanager
def ray_session(workers: int | None = None) -> Iterator:
    """Ray for the length of a run: the cluster at ``RAY_ADDRESS`` if set, else a local instance of
    ``workers`` CPUs; one already started by the caller is used as it is, and left running."""
    ray = import_ray()
    address = os.environ.get("RAY_ADDRESS")
    started = not ray.is_initialized()
    if started:
        if address and (problem := unreachable(address)):
            raise _unreachable_cluster(address, problem)
        try:
            ray.init(
                address=address,
                num_cpus=None if address else workers,
                include_dashboard=False,
                log_to_driver=False,
                configure_logging=False,
            )
        except (ConnectionError, TimeoutError) as err:  # the cluster named is not there
            raise _unreachable_cluster(address, first_line(err)) from None
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


class StorageNotShared(LfblError):
    """The run folder is on a disk that other nodes of the Ray cluster cannot see."""


SHARED_FILESYSTEMS = ("nfs", "nfs4", "cifs", "smb3", "smbfs", "ceph", "glusterfs", "lustre", "gpfs", "beegfs")
"""Filesystem types every node of a cluster can mount (``fuse.*`` counts too: s3fs, gcsfuse, ...)."""


def filesystem_of(path: Path, mounts: str) -> str:
    """The type of the filesystem holding ``path``, from the text of /proc/mounts (its longest
    mount point above the path)."""
    target = str(Path(path).resolve())
    best, kind = "", "unknown"
    for line in mounts.splitlines():
        fields = line.split()
        if len(fields) < 3:
            continue
        point = fields[1].replace("\\040", " ")
        inside = target == point or target.startswith(point.rstrip("/") + "/")
        if inside and len(point) >= len(best):
            best, kind = point, fields[2]
    return kind


def storage_problem(path: Path, nodes: int, filesystem: str) -> str:
    """Why a cluster of ``nodes`` machines cannot share a run folder on ``filesystem`` ('' when it can)."""
    if nodes <= 1 or filesystem.startswith("fuse") or filesystem in SHARED_FILESYSTEMS:
        return ""
    return (
        f"the run folder {path} is on this machine's own {filesystem} disk, but the Ray cluster spans "
        f"{nodes} machines, whose workers could not write there: give --out on a filesystem every node "
        "mounts (NFS, CephFS, Lustre, a FUSE bucket), or run without RAY_ADDRESS on this machine alone"
    )


def check_storage(out: Path) -> None:
    """With ``RAY_ADDRESS`` set, refuse a run folder the cluster's other nodes cannot see (before
    anything is written)."""
    address = os.environ.get("RAY_ADDRESS")
    mounts = Path("/proc/mounts")
    if not address or not mounts.is_file():
        return
    with ray_session() as ray:
        # nodes on one machine (several raylets, as ray.cluster_utils starts them) share its disks
        nodes = len({node.get("NodeManagerAddress") for node in ray.nodes() if node.get("Alive")})
    folder = Path(out).resolve()
    while not folder.exists():  # the folder is made later: its filesystem is its parent's
        folder = folder.parent
    if problem := storage_problem(Path(out), nodes, filesystem_of(folder, mounts.read_text())):
        raise StorageNotShared(problem)
