"""Beyond one device with JAX's own machinery: a one-axis ``jax.sharding.Mesh``, arrays split along their
leading (batch or world) dimension over it, everything else replicated, and ``jax.jit`` with explicit
in/out shardings so the compiler partitions the program and inserts the collectives (the gradient mean
of data-parallel training is an all-reduce XLA adds; nothing here reduces by hand).

Multi-host: ``initialize_distributed`` calls ``jax.distributed.initialize`` (coordinator address, process
count and id from its arguments, the ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` /
``JAX_PROCESS_ID`` variables, or a cluster JAX detects, such as SLURM); every process then runs the same
program over the global mesh. ``shard_leading`` builds a global array from host data each process holds in
full (the samplers are deterministic in (seed, step)), copying to each local device only its own slice.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA = "data"  # the training mesh axis (samples of a batch)
WORLDS = "worlds"  # the closed-loop mesh axis (simulated worlds)

def initialize_distributed(coordinator: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None) -> dict[str, int]:
    """``jax.distributed.initialize`` once per process, before any other JAX call; returns where this
    process stands. Arguments left None come from the environment variables above (JAX reads only the
    address itself; the count and id are read here) or, where those are unset, JAX's cluster detection
    (SLURM, Open MPI, Kubernetes, TPU pods)."""
    env = os.environ
    coordinator = coordinator or env.get("JAX_COORDINATOR_ADDRESS")
    if num_processes is None and env.get("JAX_NUM_PROCESSES"):
        num_processes = int(env["JAX_NUM_PROCESSES"])
    if process_id is None and env.get("JAX_PROCESS_ID"):
        process_id = int(env["JAX_PROCESS_ID"])
    if not jax.distributed.is_initialized():
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id)
    return {"process_index": jax.process_index(), "process_count": jax.process_count(),
            "local_devices": jax.local_device_count(), "devices": jax.device_count()}


def make_mesh(devices: int | None, axis: str) -> Mesh:
    """A one-axis mesh over the first ``devices`` devices (None: every device of every process)."""
    available = jax.devices()
    n = len(available) if devices is None else int(devices)
    if n < 1:
        raise ValueError(f"--devices must be >= 1, got {n}")
    if n > len(available):
        raise ValueError(f"--devices {n} asked for, but JAX sees {len(available)} "
                         f"({available[0].platform}); on CPU, XLA_FLAGS=--xla_force_host_platform_device_count=N "
                         "splits the host into N devices")
    if jax.process_count() > 1 and n != len(available):
        raise ValueError(f"a multi-process run shards over all {len(available)} devices; got --devices {n}")
    return Mesh(np.asarray(available[:n]), (axis,))


def check_divisible(size: int, mesh: Mesh, what: str) -> None:
    n = mesh.devices.size
    if size % n:
        lower, upper = size // n * n, -(-size // n) * n
        raise ValueError(f"{what} {size} cannot be split evenly over {n} devices; use a multiple of {n} "
                         f"(e.g. {upper}{f' or {lower}' if lower else ''})")


def leading(mesh: Mesh) -> NamedSharding:
    """Split the leading dimension over the mesh axis, replicate the rest."""
    return NamedSharding(mesh, PartitionSpec(mesh.axis_names[0]))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def _put(x, sharding: NamedSharding):
    """One global array with ``sharding``. One process: ``device_put`` (host data goes to each device as
    its own slice). Several: an array that already spans them is resharded by a jitted identity; host data
    is built from this process's full copy, each process filling its own devices."""
    if jax.process_count() == 1:
        return jax.device_put(x, sharding)
    if isinstance(x, jax.Array) and not x.is_fully_addressable:  # eager device_put cannot reshard it
        return jax.jit(lambda a: a, out_shardings=sharding)(x)
    if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):  # no host form
        return jax.random.wrap_key_data(_put(jax.random.key_data(x), sharding), impl=jax.random.key_impl(x))
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])


def shard_leading(tree: Any, mesh: Mesh, what: str = "batch size") -> Any:
    """Each leaf (host or device array, same leading size) as a global array split along its leading
    dimension over the mesh; each device receives only its slice (no full copy on one device first)."""
    sharding = leading(mesh)

    def put(x):
        check_divisible(np.shape(x)[0], mesh, what)
        return _put(x, sharding)

    return jax.tree_util.tree_map(put, tree)


def shard_worlds(tree: Any, mesh: Mesh, num_worlds: int) -> Any:
    """A batched env or loop state over the mesh: leaves with a leading world dimension split along it, the
    others (scalars, MJX-Warp's buffers shared by all worlds) replicated. Placement only: ``jax.jit`` gives
    the same results for any input sharding, so a leaf placed either way stays correct."""
    check_divisible(num_worlds, mesh, "worlds")
    split, repl = leading(mesh), replicated(mesh)
    return jax.tree_util.tree_map(
        lambda x: _put(x, split if np.ndim(x) and np.shape(x)[0] == num_worlds else repl), tree)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Every leaf replicated on every device of the mesh."""
    sharding = replicated(mesh)
    return jax.tree_util.tree_map(lambda x: _put(x, sharding), tree)


def is_writer() -> bool:
    """Whether this process writes files (process 0; the only one in a single-process run)."""
    return jax.process_index() == 0


def describe(mesh: Mesh | None) -> dict[str, Any]:
    """What a run's summary records about its devices."""
    if mesh is None:
        return {"devices": 1, "platform": jax.devices()[0].platform, "processes": jax.process_count()}
    d = mesh.devices.ravel()
    return {"devices": int(d.size), "platform": d[0].platform, "axis": mesh.axis_names[0],
            "processes": jax.process_count(), "device_kind": d[0].device_kind}


def mesh_for(devices: int | None, axis: str, distributed: bool = False) -> Mesh | None:
    """The commands' ``--devices N`` / ``--distributed``: initialize the multi-process runtime when asked,
    then a mesh over ``devices`` (None: all); None when that is a single device (the plain jit path)."""
    if distributed:
        initialize_distributed()
    mesh = make_mesh(devices, axis)
    return mesh if mesh.devices.size > 1 else None


DEVICES_HELP = ("devices to shard over (default: all JAX sees; on CPU, "
                "XLA_FLAGS=--xla_force_host_platform_device_count=N makes N)")
DISTRIBUTED_HELP = ("multi-host: call jax.distributed.initialize first (coordinator, process count and id from "
                    "JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID or the cluster)")
