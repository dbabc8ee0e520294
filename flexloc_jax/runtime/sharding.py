"""Devices, meshes and shardings: data-parallel training over every device of every process (`jax.sharding`).

  mesh = sharding.make_mesh(config)                   # ('data',) over all devices by default; checks the config
  state_sh = sharding.state_shardings(state, mesh, config)   # replicated, or FSDP rules for some kernels
  state = sharding.put_global(state, state_sh)
  batch_sh = sharding.batch_sharding(mesh)            # rows of every batch array split over the mesh
  shard = sharding.process_shard(batch_sh, B)         # (index, count): this process's block of each batch
  it = pipeline.BatchIterator(split, B, shard_index=shard[0], shard_count=shard[1])
  batch = sharding.shard_batch(next(it), batch_sh, B) # global jax.Arrays from each process's rows
  step = jax.jit(train_step, in_shardings=(state_sh, batch_sh, replicated), out_shardings=(state_sh, replicated))

This is the SPMD recipe of big_vision and the flax gemma example: one `jax.jit` program over a `Mesh`, inputs
and outputs placed with `NamedSharding`, XLA inserting the collectives (the gradient all-reduce, and the
BatchNorm statistics, which therefore stay global-batch statistics: a sharded step equals the single-device
step on the same global batch). No `pmap`.

Mesh axes (config.sharding):
  data   pure data parallel: the batch is split over it.
  fsdp   also splits the batch; a second name so that parameters can be split over a subset of the devices.
Parameters and optimizer state are replicated, unless `sharding.param_rules` names a rule set of PARAM_RULES;
the rule 'fsdp' splits the adapter and fusion-encoder kernels (and their Adam moments) on their largest axis
that divides by the size of mesh axis `sharding.param_axis` (ZeRO-3 / FSDP style: XLA all-gathers them where
they are used).

Multi-process (several hosts, or one process per GPU): `initialize_distributed` calls
`jax.distributed.initialize()`; every process then sees all devices of the job, reads only its rows of each
global batch and gives them to `jax.make_array_from_process_local_data`.

"""
from __future__ import annotations

import math
import os
import re
from typing import Any, Optional, Sequence

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec as P

KNOWN_AXES = ("data", "fsdp")  # Every mesh axis splits the batch; `param_axis` may also split parameters.

# Parameter sharding rules: name -> regexes matched (re.search) against the '/'-joined path of every leaf of
# the train state (params, and the optimizer's moments, whose paths end in the parameter's path). A matching
# leaf is split over `config.sharding.param_axis` on its largest axis that divides by that axis's size; every
# other leaf is replicated. Add a rule set here and name it in the config.
PARAM_RULES = {
    "replicated": (),
    # The per-modality adapters (fc1, fc2) and every kernel of the fusion transformer (qkv, out, fc1, fc2).
    "fsdp": (r"(^|/)\w+_adapter/fc\d+/kernel$", r"(^|/)fusion/.+/kernel$"),
}


# ------------------------------------------------------------------------------------------ processes


def initialize_distributed(coordinator_address: Optional[str] = None, num_processes: Optional[int] = None,
                           process_id: Optional[int] = None) -> bool:
  """Calls `jax.distributed.initialize` when this is one of several processes; returns whether it did.

  Several processes are recognised from the arguments (bin/train's flags), else the environment variables
  JAX_COORDINATOR_ADDRESS / JAX_NUM_PROCESSES / JAX_PROCESS_ID, else a SLURM step or an Open MPI job of more
  than one task (then jax detects address, count and id itself; under SLURM it also gives each task the one
  GPU numbered SLURM_LOCALID unless JAX_LOCAL_DEVICE_IDS is set). Call it before any other jax call.
  """
  env = os.environ
  address = coordinator_address or env.get("JAX_COORDINATOR_ADDRESS") or None
  count = num_processes or int(env.get("JAX_NUM_PROCESSES", "0") or 0)
  pid = process_id if process_id is not None and process_id >= 0 else env.get("JAX_PROCESS_ID")
  # CPU processes need a cross-process collectives library; gloo is jax's own (the default since 0.4.3x).
  jax.config.update("jax_cpu_collectives_implementation", "gloo")
  if address or count > 1:
    if not address or count < 1 or pid is None:
      raise ValueError("multi-process launch: give all of --coordinator_address, --num_processes, --process_id "
                       f"(or JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID); got address "
                       f"{address!r}, count {count or None}, id {pid}")
    if count == 1:
      return False
    pid = int(pid)
    if not 0 <= pid < count:
      raise ValueError(f"--process_id: expected 0..{count - 1}, got {pid}")
    jax.distributed.initialize(address, count, pid)
    _first_collective()
    return True
  slurm_tasks = int(env.get("SLURM_STEP_NUM_TASKS", env.get("SLURM_NTASKS", "1")) or 1)
  if ("SLURM_PROCID" in env and slurm_tasks > 1) or int(env.get("OMPI_COMM_WORLD_SIZE", "1") or 1) > 1:
    jax.distributed.initialize()  # Cluster auto-detection (SLURM, Open MPI).
    _first_collective()
    return True
  return False


def _first_collective() -> None:
  """One all-device collective while the processes are still in step (they just joined).

  On CPU the gloo context of a device set is set up at its first collective, and that set-up waits only 30 s
  for the other processes (measured, jax 0.10: "Gloo context initialization failed: DEADLINE_EXCEEDED"); a
  process still compiling the train step, or building the data cache, can lag longer. Once the context
  exists, later collectives wait for a lagging process (tested with a 45 s lag).
  """
  barrier("flexloc: all processes joined")


HOST_DEVICE_FLAG = "--xla_force_host_platform_device_count"


def set_host_devices(count: int = -1, batch_sizes: Sequence[int] = ()) -> int:
  """Makes XLA's CPU backend expose `count` host devices (-1: one per core), so the data-parallel mesh puts
  one shard of each batch on every core: XLA's CPU convolutions and small matmuls barely use a second
  core within one program. With -1 the count is capped to the largest one that divides every batch size in
  `batch_sizes`. Must run before the first jax computation; returns the count in force. It does nothing
  (and returns 0) when XLA_FLAGS already sets the count, when `count` is 1, or when a jax backend already
  exists. Only the host platform is affected: on a GPU machine the mesh still uses the GPUs.
  """
  flags = os.environ.get("XLA_FLAGS", "")
  if HOST_DEVICE_FLAG in flags or count == 1:
    return 0
  from jax._src import xla_bridge
  if getattr(xla_bridge, "_backends", None):
    return 0
  if count < 0:
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    count = max(c for c in range(1, cores + 1) if all(b % c == 0 for b in batch_sizes))
  if count > 1:
    os.environ["XLA_FLAGS"] = f"{flags} {HOST_DEVICE_FLAG}={count}".strip()
  return count


def is_primary() -> bool:
  """Process 0: the only one that writes logs, metrics and reports."""
  return jax.process_index() == 0


def barrier(name: str) -> None:
  """Waits until every process reaches `name` (no-op with one process)."""
  if jax.process_count() > 1:
    from jax.experimental import multihost_utils
    multihost_utils.sync_global_devices(name)


# ------------------------------------------------------------------------------------------ mesh


def _fmt_mesh(axes, shape) -> str:
  return ", ".join(f"{a}={s}" for a, s in zip(axes, shape))


def mesh_shape(config, num_devices: int) -> tuple[tuple[str, ...], tuple[int, ...]]:
  """(axis names, axis sizes) of `config.sharding` over `num_devices`; one-line ValueError on a bad config."""
  sh = config.sharding
  axes, shape = tuple(sh.mesh_axes), [int(v) for v in sh.mesh_shape]
  for a in axes:
    if a not in KNOWN_AXES:
      raise ValueError(f"config.sharding.mesh_axes: unknown mesh axis {a!r}; expected names from {KNOWN_AXES}")
  if len(set(axes)) != len(axes) or not axes:
    raise ValueError(f"config.sharding.mesh_axes {axes}: expected distinct names from {KNOWN_AXES}")
  if len(shape) != len(axes):
    raise ValueError(f"config.sharding.mesh_shape {tuple(shape)}: expected one size per axis of "
                     f"config.sharding.mesh_axes {axes}")
  if shape.count(-1) > 1 or any(s < 1 and s != -1 for s in shape):
    raise ValueError(f"config.sharding.mesh_shape {tuple(shape)}: expected sizes >= 1 and at most one -1")
  known = math.prod(s for s in shape if s != -1)
  if -1 in shape:
    if num_devices % known:
      raise ValueError(f"config.sharding.mesh_shape {tuple(shape)}: {num_devices} devices do not divide by {known}")
    shape[shape.index(-1)] = num_devices // known
  if math.prod(shape) != num_devices:
    raise ValueError(f"config.sharding.mesh_shape {tuple(shape)} needs {math.prod(shape)} devices, but this job "
                     f"has {num_devices} (use -1 for 'all the others')")
  if sh.param_axis not in axes:
    raise ValueError(f"config.sharding.param_axis: unknown mesh axis {sh.param_axis!r}; expected one of "
                     f"config.sharding.mesh_axes {axes}")
  if sh.param_rules not in PARAM_RULES:
    raise ValueError(f"config.sharding.param_rules: unknown rule set {sh.param_rules!r}; expected one of "
                     f"{tuple(PARAM_RULES)}")
  t = config.train
  for name in ("batch_size", "eval_batch_size"):
    b = int(getattr(t, name))
    if b % num_devices:
      raise ValueError(f"config.train.{name} {b} does not divide by the {num_devices} devices of the mesh "
                       f"({_fmt_mesh(axes, shape)}); use a multiple of {num_devices}")
  return axes, tuple(shape)


def make_mesh(config, devices: Optional[Sequence[jax.Device]] = None) -> Mesh:
  """The mesh of `config.sharding` over `devices` (default: every device of every process)."""
  devices = list(jax.devices() if devices is None else devices)
  axes, shape = mesh_shape(config, len(devices))
  # Auto axes: the classic GSPMD mode, where shardings are placed on a jit's inputs and outputs and XLA
  # propagates them through the model (jax 0.10's make_mesh default, Explicit, types every op's sharding).
  return jax.make_mesh(shape, axes, axis_types=(AxisType.Auto,) * len(axes), devices=devices)


def single_device_mesh(device: Optional[jax.Device] = None) -> Mesh:
  """A ('data',) mesh of one device (the first local one by default)."""
  device = jax.local_devices()[0] if device is None else device
  return Mesh(np.array([device]), ("data",), axis_types=(AxisType.Auto,))


# ------------------------------------------------------------------------------------------ shardings


def replicated(mesh: Mesh) -> NamedSharding:
  return NamedSharding(mesh, P())


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """Leading (batch) axis over every mesh axis, the rest replicated: applies to arrays of any rank."""
  return NamedSharding(mesh, P(tuple(mesh.axis_names)))


def _path_name(key_path) -> str:
  return jax.tree_util.keystr(key_path, simple=True, separator="/")


def param_spec(name: str, shape: Sequence[int], rules: Sequence[str], axis: str, axis_size: int) -> P:
  """The PartitionSpec of one leaf: its largest axis that divides by `axis_size` over `axis` when `name`
  matches one of `rules`, else replicated."""
  if not shape or not any(re.search(r, name) for r in rules):
    return P()
  for dim in sorted(range(len(shape)), key=lambda d: -shape[d]):  # Largest first; ties: the earlier axis.
    if shape[dim] % axis_size == 0:
      return P(*([None] * dim + [axis]))
  return P()


def tree_shardings(tree: Any, mesh: Mesh, config) -> Any:
  """NamedShardings of every leaf of `tree` (a train state, or any pytree of its parts) per config.sharding."""
  sh = config.sharding
  rules = PARAM_RULES[sh.param_rules]
  size = mesh.shape[sh.param_axis]
  return jax.tree_util.tree_map_with_path(
      lambda path, x: NamedSharding(mesh, param_spec(_path_name(path), np.shape(x), rules, sh.param_axis, size)),
      tree)


def state_shardings(state: Any, mesh: Mesh, config) -> Any:
  """Same structure as the train state: params and optimizer moments by the rules, the rest replicated."""
  return tree_shardings(state, mesh, config)


def abstract(tree: Any, shardings: Any) -> Any:
  """ShapeDtypeStructs of `tree` carrying `shardings` (restore targets for orbax, for example)."""
  return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(np.shape(x), x.dtype, sharding=s), tree, shardings)


def put_global(tree: Any, shardings: Any) -> Any:
  """Host (or single-device) values, identical on every process, placed as global arrays of `shardings`."""
  if jax.process_count() == 1:
    return jax.device_put(tree, shardings)

  def put(x, s):
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, s, lambda index: x[index])

  return jax.tree.map(put, tree, shardings)


def to_host(tree: Any) -> Any:
  """Numpy copies of (possibly multi-process) global arrays: every process gets the full values."""
  def get(x):
    if not isinstance(x, jax.Array) or x.is_fully_addressable:
      return np.asarray(x)
    if x.is_fully_replicated:
      return np.asarray(x.addressable_data(0))
    from jax.experimental import multihost_utils
    return np.asarray(multihost_utils.process_allgather(x, tiled=True))
  return jax.tree.map(get, tree)


# ------------------------------------------------------------------------------------------ batches


def process_shard(sharding: NamedSharding, global_rows: int) -> tuple[int, int]:
  """(index, count): this process holds rows [index * B / count, (index + 1) * B / count) of every global batch
  of B = `global_rows` rows placed with `sharding` (its devices' rows must be one contiguous block)."""
  index_map = sharding.addressable_devices_indices_map((global_rows,))
  blocks = sorted({(s[0].start or 0, global_rows if s[0].stop is None else s[0].stop) for s in index_map.values()})
  start, stop = blocks[0][0], blocks[-1][1]
  if any(a[1] != b[0] for a, b in zip(blocks, blocks[1:])) or global_rows % (stop - start) or start % (stop - start):
    raise ValueError(f"mesh {dict(sharding.mesh.shape)}: the devices of process {jax.process_index()} hold rows "
                     f"{blocks} of a {global_rows}-row batch, not one equal contiguous block; order the mesh "
                     "devices by process")
  return start // (stop - start), global_rows // (stop - start)


def shard_batch(local_batch: dict, sharding: NamedSharding, global_rows: int) -> dict:
  """This process's rows of each array -> global jax.Arrays of `global_rows` rows placed with `sharding`."""
  return {k: jax.make_array_from_process_local_data(sharding, v, (global_rows,) + v.shape[1:])
          for k, v in local_batch.items()}
