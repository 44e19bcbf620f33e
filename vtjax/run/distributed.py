"""Data-parallel and multi-host runs: joining the processes of a run, the device mesh, and
global arrays built from what each process holds.

A run has P processes (1 unless started as a multi-host run), each with its local devices. The
mesh is one axis, `data`, over the first `train.devices` local devices of every process (all of
them by default). Parameters and optimiser state are replicated on every device; the global
batch `train.batch_size` is split over the `data` axis, and each process reads only its rows
(`process_rows`) of every global batch. `jax.jit` with these shardings then computes the same
step as one device: XLA inserts the gradient reduction itself.

    distributed.add_arguments(parser)              # --coordinator, --num-processes, --process-id
    distributed.initialize_from(args)              # before any other JAX use
    mesh = distributed.make_mesh(config.train.devices)
    distributed.check_batch(config.train.batch_size, mesh)
    state = distributed.replicate(state, mesh)
    batch = distributed.place_batch(local_rows, mesh)

A multi-host run is requested by arguments (the `--coordinator`, `--num-processes`,
`--process-id` flags), else by the environment variables `VTJAX_COORDINATOR` (host:port of
process 0), `VTJAX_NUM_PROCESSES` and `VTJAX_PROCESS_ID`, else by a SLURM job step of several
tasks (JAX's own detection reads `SLURM_*`; it makes one device visible per task, so launch one
task per GPU). Otherwise the run is one process and nothing is initialised.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
from collections.abc import Callable, Mapping
from typing import Any

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from vtjax.config import ConfigError
from vtjax.errors import VtjaxError

AXIS = "data"
ENV_COORDINATOR = "VTJAX_COORDINATOR"
ENV_NUM_PROCESSES = "VTJAX_NUM_PROCESSES"
ENV_PROCESS_ID = "VTJAX_PROCESS_ID"
_SLURM_TASKS = "SLURM_NTASKS"
# The longest error message process 0 shares with the others (`on_main`).
_MESSAGE_BYTES = 16384
_SLURM_STEP = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_PROCID", "SLURM_LOCALID")


def _int_setting(value: Any, name: str) -> int | None:
    if value is None or value == "":
        return None
    try:
        return int(value)
    except ValueError:
        raise ConfigError(f"{name}={value!r} must be an integer") from None


def settings(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    environ: Mapping[str, str] = os.environ,
) -> dict | None:
    """`{"coordinator", "num_processes", "process_id"}` of an explicitly requested multi-host
    run (arguments win over the `VTJAX_*` variables), or None when none is requested or it has
    one process. A partial request is an error naming what is missing."""
    values = {
        "coordinator": coordinator or environ.get(ENV_COORDINATOR) or None,
        "num_processes": _int_setting(
            num_processes if num_processes is not None else environ.get(ENV_NUM_PROCESSES),
            f"--num-processes / {ENV_NUM_PROCESSES}",
        ),
        "process_id": _int_setting(
            process_id if process_id is not None else environ.get(ENV_PROCESS_ID),
            f"--process-id / {ENV_PROCESS_ID}",
        ),
    }
    given = [key for key, value in values.items() if value is not None]
    if not given:
        return None
    flags = {
        "coordinator": f"--coordinator HOST:PORT / {ENV_COORDINATOR}",
        "num_processes": f"--num-processes P / {ENV_NUM_PROCESSES}",
        "process_id": f"--process-id I / {ENV_PROCESS_ID}",
    }
    missing = [flags[key] for key, value in values.items() if value is None]
    if missing:
        raise ConfigError(
            f"a multi-host run needs all of coordinator, num_processes and process_id; "
            f"missing: {', '.join(missing)}"
        )
    count, index = values["num_processes"], values["process_id"]
    if count < 1 or not 0 <= index < count:
        raise ConfigError(
            f"--process-id {index} must be in 0..{count - 1} for --num-processes {count}"
        )
    if ":" not in values["coordinator"]:
        raise ConfigError(f"--coordinator {values['coordinator']!r} must be HOST:PORT")
    return values if count > 1 else None


def _slurm_job_step(environ: Mapping[str, str]) -> bool:
    """A SLURM job step of several tasks, which JAX's cluster detection can join."""
    present = all(name in environ for name in (_SLURM_TASKS, *_SLURM_STEP))
    return present and int(environ[_SLURM_TASKS]) > 1


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    environ: Mapping[str, str] = os.environ,
) -> bool:
    """Joins the processes of a multi-host run (`jax.distributed.initialize`); True if it did.

    Call it first, before anything touches a JAX device. Explicit settings (arguments or
    `VTJAX_*`) make every local device visible; a SLURM step uses JAX's detection. A run that
    asked for nothing stays one process and this returns False.
    """
    if jax.distributed.is_initialized():
        return True
    explicit = settings(coordinator, num_processes, process_id, environ)
    if explicit is not None:
        jax.distributed.initialize(
            coordinator_address=explicit["coordinator"],
            num_processes=explicit["num_processes"],
            process_id=explicit["process_id"],
            # Explicit means explicit: no launcher detection that would narrow the devices.
            cluster_detection_method="deactivate",
        )
        return True
    if _slurm_job_step(environ):
        jax.distributed.initialize()
        return True
    return False


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The multi-host flags of a CLI (`initialize_from` reads them; `VTJAX_*` fill the gaps)."""
    group = parser.add_argument_group(
        "multi-host run (docs/scaling.md; or the VTJAX_COORDINATOR, VTJAX_NUM_PROCESSES, "
        "VTJAX_PROCESS_ID variables)"
    )
    group.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0")
    group.add_argument("--num-processes", type=int, metavar="P", help="processes of the run")
    group.add_argument("--process-id", type=int, metavar="I", help="this process, 0..P-1")


def initialize_from(args: argparse.Namespace, environ: Mapping[str, str] = os.environ) -> bool:
    """`initialize` with the flags `add_arguments` added; call it before any JAX device use."""
    return initialize(args.coordinator, args.num_processes, args.process_id, environ)


def shutdown() -> None:
    """Leaves the multi-host run, if this process joined one (call it at the CLI's end)."""
    if jax.distributed.is_initialized():
        jax.distributed.shutdown()


def is_single_process() -> bool:
    """True unless this process is one of several of a multi-host run."""
    return jax.process_count() == 1


def is_main_process() -> bool:
    """True on process 0, the one that writes logs, metrics and plots."""
    return jax.process_index() == 0


def on_main(fn: Callable[[], Any]) -> Any:
    """Runs `fn()` on process 0 alone (the workdir lock and the files only it writes) and
    returns its result there (None elsewhere). Every process then stops with what process 0
    raised: a `VtjaxError` with the same type and message, any other as a RuntimeError quoting
    it, so a refused multi-host run ends everywhere with one message instead of leaving the
    other processes waiting in their first collective."""
    if jax.process_count() == 1:
        return fn()
    result, failure = None, None
    if is_main_process():
        try:
            result = fn()
        except Exception as error:  # shared with the other processes below, then re-raised
            failure = error
    kind, said = 0, ""
    if isinstance(failure, VtjaxError):
        # The class travels by name; every process runs the same code.
        kind, said = 1, f"{type(failure).__module__}:{type(failure).__qualname__}\n{failure}"
    elif failure is not None:
        kind, said = 2, str(failure)
    text = np.zeros(_MESSAGE_BYTES, np.uint8)
    encoded = np.frombuffer(said.encode()[:_MESSAGE_BYTES], np.uint8)
    text[: len(encoded)] = encoded
    from jax.experimental import multihost_utils

    shared = multihost_utils.broadcast_one_to_all({"kind": np.int32(kind), "text": text})
    if failure is not None:
        raise failure
    kind = int(shared["kind"])
    if kind == 0:
        return result
    message = bytes(shared["text"]).rstrip(b"\0").decode(errors="replace")
    if kind == 1:
        name, message = message.split("\n", 1)
        module, qualname = name.split(":")
        raise _user_error(module, qualname, message)
    raise RuntimeError(f"process 0 failed: {message}")


def _user_error(module: str, qualname: str, message: str) -> VtjaxError:
    """The VtjaxError `module:qualname` that process 0 raised, made from its message: the class
    itself, else its nearest base that takes a message alone (`LockHeld` also takes a holder)."""
    found: Any = importlib.import_module(module)
    for part in qualname.split("."):
        found = getattr(found, part, None)
    bases = found.__mro__ if isinstance(found, type) else ()
    for cls in (*bases, VtjaxError):
        if issubclass(cls, VtjaxError):
            try:
                return cls(message)
            except TypeError:
                continue
    return VtjaxError(message)


def from_main(make: Callable[[], Any], shapes: Callable[[], Any]) -> Any:
    """What `make()` computes on process 0, on every process (numpy leaves; `make()` itself
    with one process). The others never call `make`; `shapes()` gives them its shapes and
    dtypes (e.g. `jax.eval_shape`).

    This is how a fresh run's initial state reaches every process: `state.init_state` commits
    it to global device 0, which only process 0 holds, and process 0's values are then those of
    a one-process run bit for bit.
    """
    if jax.process_count() == 1:
        return make()
    if is_main_process():
        tree = jax.tree.map(np.asarray, make())
    else:
        tree = jax.tree.map(lambda shape: np.zeros(shape.shape, shape.dtype), shapes())
    from jax.experimental import multihost_utils

    return multihost_utils.broadcast_one_to_all(tree)


def largest(value: int) -> int:
    """The largest of `value` over the processes of the run (every process must call it)."""
    if jax.process_count() == 1:
        return value
    from jax.experimental import multihost_utils

    return int(np.max(multihost_utils.process_allgather(np.int32(value))))


def make_mesh(devices: int = 0) -> Mesh:
    """A 1-D mesh, axis `data`, over the first `devices` local devices of every process
    (0: all), ordered by process so that process i holds the i-th block of rows.

    The axis is `Auto`: XLA propagates the shardings through the model, which needs no
    annotations of its own.
    """
    local = len(jax.local_devices())
    count = local if devices == 0 else devices
    if not 0 < count <= local:
        raise ConfigError(
            f"train.devices={devices} but each process has {local} "
            f"{jax.default_backend()} device(s): use 1..{local}, or 0 for all"
        )
    by_process: dict[int, list] = {}
    for device in sorted(jax.devices(), key=lambda d: (d.process_index, d.id)):
        by_process.setdefault(device.process_index, []).append(device)
    chosen = [device for index in sorted(by_process) for device in by_process[index][:count]]
    return Mesh(np.array(chosen), (AXIS,), axis_types=(AxisType.Auto,))


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array (parameters, optimiser state, step outputs)."""
    return NamedSharding(mesh, P())


def rows(mesh: Mesh) -> NamedSharding:
    """The leading (batch) axis split over `data`."""
    return NamedSharding(mesh, P(AXIS))


def _processes(mesh: Mesh) -> int:
    return len({device.process_index for device in mesh.devices.flat})


def check_batch(batch_size: int, mesh: Mesh, field: str = "train.batch_size") -> None:
    """Raises ConfigError unless the global batch splits evenly over the mesh's devices."""
    devices, processes = mesh.size, _processes(mesh)
    if batch_size % devices == 0:
        return
    per_process = f" ({processes} processes x {devices // processes})" if processes > 1 else ""
    raise ConfigError(
        f"{field}={batch_size} does not divide over the {devices} devices of the run"
        f"{per_process}: set {field} to a multiple of {devices} "
        f"(e.g. {max(devices, batch_size // devices * devices)}), or use fewer devices with "
        f"--set train.devices=N"
    )


def process_rows(batch_size: int) -> slice:
    """The rows of a global batch of `batch_size` that this process reads."""
    count = jax.process_count()
    local = batch_size // count
    return slice(jax.process_index() * local, (jax.process_index() + 1) * local)


def padded_size(batch_size: int, mesh: Mesh) -> int:
    """The smallest batch of at least `batch_size` rows that splits evenly over the mesh (an
    evaluation batch is padded to it; its padding rows weigh 0)."""
    return math.ceil(batch_size / mesh.size) * mesh.size


def local_rows(batch: dict, batch_size: int) -> dict:
    """This process's rows (`process_rows`) of the global host batch `{name: [batch_size, ...]}`
    that every process holds whole (evaluation reads every window on every process)."""
    return {name: np.asarray(value)[process_rows(batch_size)] for name, value in batch.items()}


def gather(array: jax.Array) -> np.ndarray:
    """The whole of a global array as numpy on every process (all of them must call it)."""
    if array.is_fully_addressable:
        return np.asarray(array)
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(array, tiled=True))


def place_batch(local: dict, mesh: Mesh) -> dict:
    """Global `[B, ...]` arrays split over `data` from this process's rows `{name: [B/P, ...]}`
    (numpy), P being the number of processes."""
    sharding = rows(mesh)
    return jax.tree.map(
        lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), local
    )


def replicate(tree: Any, mesh: Mesh) -> Any:
    """`tree` (the same values on every process) as arrays replicated over the mesh.

    Every leaf goes through a host copy: `device_put` could alias the existing device buffer,
    which the donating train step would then delete under the caller's feet.
    """
    sharding = replicated(mesh)
    return jax.tree.map(
        lambda x: jax.make_array_from_process_local_data(sharding, np.array(x)), tree
    )


def replicated_shapes(tree: Any, mesh: Mesh) -> Any:
    """Shapes and dtypes of `tree` with the replicated sharding: the target that makes Orbax
    restore a checkpoint straight onto the mesh, whatever mesh wrote it."""
    sharding = replicated(mesh)
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)


def describe(mesh: Mesh) -> dict:
    """Device and process counts of the run, for its metadata and metrics."""
    return {
        "platform": mesh.devices.flat[0].platform,
        "devices": int(mesh.size),
        "processes": _processes(mesh),
        "process_index": jax.process_index(),
        "local_devices": int(mesh.size) // _processes(mesh),
    }
