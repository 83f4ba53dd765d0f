"""Data parallelism over the environment axis: one run on several devices (and hosts) with JAX's own SPMD
partitioner.

A run's mesh is 1-D, axis "envs" (`env_mesh`). The driver jits a method's chunk with every checkpointed leaf
replicated except the per-environment arrays a fixed-task run carries between batches; inside the chunk the
pure code marks its per-environment arrays with `constrain` (lifetimes, agent state, K/V cache, update window,
PPO minibatches), and XLA's partitioner splits every computation that follows them and inserts the collectives
(gradient and loss-statistic all-reduces, the minibatch gathers). Outside a mesh of more than one device
`constrain` does nothing, so the one-device program is unchanged. Random draws do not depend on the sharding
(`jax_threefry_partitionable`, JAX's default), so N devices see the same environments and minibatches as one.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

ENV_AXIS = "envs"


# XLA:CPU ends the process when one device's thread has waited 40 s for the others at a collective
# (rendezvous.cc: "Termination timeout ... Exiting to ensure a consistent program state"): on a loaded 2-core
# host a device's thread can be starved that long (2026-12-22: three cpu pre-training runs on 2 virtual devices
# died that way within minutes, beside a test run). A day instead; a value the user set in XLA_FLAGS stays.
PATIENT_COLLECTIVES = {
    "--xla_cpu_collective_call_terminate_timeout_seconds": "86400",
    "--xla_cpu_collective_call_warn_stuck_timeout_seconds": "600",
}


def start_cpu_devices(devices: int | None) -> None:
    """Before JAX's backends start (xminigrid starts them at import): provide `devices` virtual CPU devices
    where the host is a CPU (harmless where an accelerator is the default backend), whose collectives wait for
    a starved device instead of ending the process (PATIENT_COLLECTIVES). None or 1: nothing."""
    if devices and devices > 1:
        flags = os.environ.get("XLA_FLAGS", "")
        missing = [f"{k}={v}" for k, v in PATIENT_COLLECTIVES.items() if k not in flags]
        os.environ["XLA_FLAGS"] = " ".join([flags, *missing]).strip()
        jax.config.update("jax_num_cpu_devices", int(devices))


def env_mesh(num_devices: int | None = None) -> jax.sharding.Mesh:
    """A 1-D mesh over the first num_devices devices of every process (None: all of them)."""
    available = jax.device_count()
    n = available if num_devices is None else int(num_devices)
    if not 1 <= n <= available:
        raise ValueError(f"devices={num_devices}: this run sees {available} device(s); allowed values: 1..{available}")
    # Auto axes: XLA's partitioner propagates the constraints through the pure code (Explicit axes, make_mesh's
    # default, would make every constraint an assertion on a sharding-typed program)
    return jax.make_mesh((n,), (ENV_AXIS,), devices=jax.devices()[:n], axis_types=(jax.sharding.AxisType.Auto,))


def num_shards() -> int:
    """Size of the active mesh's env axis (1 outside a mesh)."""
    mesh = jax.sharding.get_abstract_mesh()
    if mesh.empty or ENV_AXIS not in mesh.axis_names:
        return 1
    return int(mesh.shape[ENV_AXIS])


def constrain(x: jax.Array, axis: int = 0) -> jax.Array:
    """Mark axis `axis` of x as the (sharded) environment axis; identity outside a multi-device mesh."""
    if num_shards() == 1:
        return x
    return jax.lax.with_sharding_constraint(x, PartitionSpec(*(None,) * axis, ENV_AXIS))


def constrain_tree(tree, axis: int = 0):
    return jax.tree.map(lambda x: constrain(x, axis), tree)


def replicated(mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def env_sharded(mesh, axis: int = 0) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(*(None,) * axis, ENV_AXIS))


def put(tree, shardings):
    """Host values (identical on every process) as global arrays with the given shardings. Works on one host
    and across hosts, where `jax.device_put` cannot address the other processes' devices."""

    def one(x, s):
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            # typed keys travel as their raw data (a trailing axis the sharding leaves whole)
            return jax.random.wrap_key_data(one(jax.random.key_data(x), s), impl=jax.random.key_impl(x))
        x = np.asarray(jax.device_get(x)) if not isinstance(x, np.ndarray) else x
        return jax.make_array_from_callback(x.shape, s, lambda idx: x[idx])

    return jax.tree.map(one, tree, shardings)


def fetch(tree):
    """Replicated global arrays to host numpy (each process reads its own copy)."""

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return np.asarray(x.addressable_shards[0].data)
        return np.asarray(jax.device_get(x))

    return jax.tree.map(one, tree)
