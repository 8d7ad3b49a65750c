"""Several processes as one job (JAX's multi-controller runtime, `jax.distributed`): the
launch options eval.py and train.py share, and the few cross-process operations they use.

One process runs per host (or several on one machine); process 0's address is the
coordinator. Every process runs the same program on the same inputs and owns a share of
the work: the sweep's rows live on its local devices of one global mesh (order_jax.evaluate),
training owns a contiguous block of the seeds (order_jax.pipeline). Process 0 writes the
shared outputs. The sweep's results travel through XLA's CPU collectives (gloo over TCP);
small host values (training metrics, a config) through the coordination service's key-value
store. Every cross-process step first waits at a coordination-service barrier (WAIT_S):
gloo gives up on a peer after 30 s, and one process can reach a gather much later than
another (it compiled more slowly, or wrote a log).

This module imports no JAX at import time: the options are parsed before XLA_FLAGS are set.

  add_arguments(parser)             --coordinator HOST:PORT|auto, --num-processes N, --process-id I
                                    (defaults: $JAX_COORDINATOR_ADDRESS, $JAX_NUM_PROCESSES,
                                    $JAX_PROCESS_ID)
  Launch; launch_from_args(args)    the checked options -> a Launch, or None for one process
                                    (a bad value: ValueError naming the option)
  initialize(launch)                jax.distributed.initialize, before any computation
  Processes; current()              this process's index and the process count; its share of
                                    a list, gathering small JSON values, a barrier (every
                                    process must make the same sequence of these calls)
  share(items, index, count)        the contiguous block of `items` process `index` owns
  put(x, sharding), put_tree        host data (the same on every process) -> a global jax.Array
  fetch(x)                          a global jax.Array -> numpy, on every process (a collective)
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os

ENV_COORDINATOR, ENV_COUNT, ENV_INDEX = "JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"
AUTO = "auto"
WAIT_S = 4 * 3600   # how long a process waits for the others at a barrier or gather
_SEQUENCE = itertools.count()   # names each barrier / gather: the same sequence on every process
HELP = ("several processes as one job (jax.distributed; one process per host, process 0's "
        "address is the coordinator; every process gets the same other options). One process "
        "when none of these is given")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("multi-process (jax.distributed)", HELP)
    g.add_argument("--coordinator", default=os.environ.get(ENV_COORDINATOR), metavar="HOST:PORT|auto",
                   help=f"process 0's host and a free port, the same for every process; 'auto': "
                        f"jax's cluster detection (SLURM, Open MPI, ...) supplies all three "
                        f"(default ${ENV_COORDINATOR})")
    g.add_argument("--num-processes", default=os.environ.get(ENV_COUNT), metavar="N",
                   help=f"how many processes the job has (default ${ENV_COUNT}, else 1)")
    g.add_argument("--process-id", default=os.environ.get(ENV_INDEX), metavar="I",
                   help=f"this process's index, 0 .. N-1; 0 writes the outputs (default ${ENV_INDEX})")


@dataclasses.dataclass(frozen=True)
class Launch:
    coordinator: str                 # HOST:PORT, or AUTO
    num_processes: int | None        # None only with AUTO
    process_id: int | None


def _int(value, flag: str) -> int | None:
    if value is None or value == "":
        return None
    try:
        return int(value)
    except (TypeError, ValueError):
        raise ValueError(f"{flag}: expected an integer, got {value!r}") from None


def launch_from_args(args) -> Launch | None:
    """The Launch the options ask for, or None (one process, jax.distributed not started).
    Raises ValueError('--flag: why') for an inconsistent or malformed set."""
    coordinator = args.coordinator or None
    n = _int(args.num_processes, "--num-processes")
    i = _int(args.process_id, "--process-id")
    if n is not None and n < 1:
        raise ValueError(f"--num-processes: expected N >= 1, got {n}")
    if coordinator == AUTO:
        return Launch(AUTO, n, i)
    if coordinator is None:
        if n is not None and n > 1:
            raise ValueError(f"--coordinator: needed with --num-processes {n} (process 0's HOST:PORT)")
        if i not in (None, 0):
            raise ValueError(f"--process-id: {i} without --coordinator and --num-processes")
        return None
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--coordinator: expected HOST:PORT (a port in 1..65535) or 'auto', "
                         f"got {coordinator!r}")
    for value, flag in ((n, "--num-processes"), (i, "--process-id")):
        if value is None:
            raise ValueError(f"{flag}: needed with --coordinator HOST:PORT")
    if not 0 <= i < n:
        raise ValueError(f"--process-id: expected 0 .. {n - 1} (--num-processes {n}), got {i}")
    return Launch(coordinator, n, i)


def initialize(launch: Launch | None) -> None:
    """Starts jax.distributed for `launch` (nothing for None). Must run before the first JAX
    computation: the CPU backend is built knowing its peers, with gloo collectives (jax's
    default; set explicitly so a changed default cannot leave the processes unable to gather)."""
    if launch is None:
        return
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if launch.coordinator == AUTO:
        jax.distributed.initialize(num_processes=launch.num_processes, process_id=launch.process_id)
    else:
        jax.distributed.initialize(coordinator_address=launch.coordinator,
                                   num_processes=launch.num_processes, process_id=launch.process_id)


def share(items, index: int, count: int) -> tuple:
    """Process `index`'s contiguous block of `items` (sizes differ by at most one, the first
    blocks the larger); every process owns at least one item."""
    items = tuple(items)
    if count > len(items):
        raise ValueError(f"{count} processes for {len(items)} item(s): every process needs at "
                         "least one (fewer processes, or more seeds)")
    size, extra = divmod(len(items), count)
    start = index * size + min(index, extra)
    return items[start:start + size + (index < extra)]


@dataclasses.dataclass(frozen=True)
class Processes:
    """This process's place in the job; Processes() is the one-process job."""

    index: int = 0
    count: int = 1

    @property
    def lead(self) -> bool:
        """Process 0: the one that writes shared outputs."""
        return self.index == 0

    def share(self, items) -> tuple:
        return share(items, self.index, self.count)

    def offset(self, items) -> int:
        """The position in `items` of this process's first item."""
        return sum(len(share(items, p, self.count)) for p in range(self.index))

    def gather(self, value) -> list:
        """[value of process 0, value of process 1, ...] on every process, for small JSON
        values (floats round-trip exactly), through the coordination service's key-value
        store. Every process must call it."""
        if self.count == 1:
            return [value]
        client, key = _client(), f"order_jax/gather/{next(_SEQUENCE)}"
        client.key_value_set(f"{key}/{self.index}", json.dumps(value))
        return [json.loads(client.blocking_key_value_get(f"{key}/{p}", WAIT_S * 1000))
                for p in range(self.count)]

    def barrier(self, name: str) -> None:
        """Returns when every process has reached this barrier (the coordination service's,
        no XLA collective). Every process must call it."""
        if self.count > 1:
            _client().wait_at_barrier(f"order_jax/{name}/{next(_SEQUENCE)}", WAIT_S * 1000)


def _client():
    """jax.distributed's coordination-service client (through orbax's public accessor)."""
    from orbax.checkpoint import multihost

    return multihost.get_jax_distributed_client()


def current() -> Processes:
    import jax

    return Processes(jax.process_index(), jax.process_count())


def put(x, sharding):
    """A host array, the same on every process, as a jax.Array with `sharding`: each process
    places only the shards of its own devices (device_put when it owns them all)."""
    import jax
    import numpy as np

    if sharding.is_fully_addressable:
        return jax.device_put(x, sharding)
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def put_tree(tree, sharding):
    import jax

    return jax.tree.map(lambda x: put(x, sharding), tree)


def fetch(x):
    """A jax.Array as numpy on every process; shards on other processes' devices are gathered
    (a collective: every process must call it)."""
    import numpy as np

    if x.is_fully_addressable:
        return np.asarray(x)
    from jax.experimental import multihost_utils

    current().barrier("fetch")   # all arrive together: gloo waits only 30 s for a peer
    return np.asarray(multihost_utils.process_allgather(x, tiled=True))
