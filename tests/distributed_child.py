"""One process of a small jax.distributed job (tests/test_distributed.py): gathers a JSON
value that differs in size between processes, and fetches a global array placed from a host
array every process holds; prints what it got as one JSON line.

    python tests/distributed_child.py HOST:PORT N I
"""

import json
import sys

from order_jax import distributed, xla_flags


def main(coordinator: str, n: int, i: int) -> None:
    xla_flags.set_host_devices(2)   # two devices per process: four in the global mesh
    distributed.initialize(distributed.Launch(coordinator, n, i))
    import jax
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    procs = distributed.current()
    gathered = procs.gather({"index": procs.index, "items": list(range(procs.index + 2)), "x": 0.1})
    host = np.arange(12, dtype=np.float32).reshape(4, 3) * 1.5
    mesh = Mesh(np.array(jax.devices()), ("rows",))
    x = distributed.put(host, NamedSharding(mesh, PartitionSpec("rows")))
    doubled = jax.jit(lambda a: a * 2)(x)
    procs.barrier("distributed_child")
    print(json.dumps({"process": [procs.index, procs.count], "devices": len(jax.devices()),
                      "local_devices": len(jax.local_devices()), "gathered": gathered,
                      "addressable": bool(doubled.is_fully_addressable),
                      "fetched": distributed.fetch(doubled).tolist(),
                      "offset": procs.offset((10, 11, 12)), "share": list(procs.share((10, 11, 12)))}),
          flush=True)


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
