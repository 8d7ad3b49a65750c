"""Peak memory of the decision head's data step: the frozen VQ encoder over every row's
observation and next observation, 3 training seeds (pipeline.phase_inits' head data).

    /usr/bin/time -v python benchmarks/head_data_memory.py ROWS

Random maze2d-sized rows (4 factors, 2 actions, the quick preset's VQ); the script prints
which order_jax it ran and the shapes; the peak ("Maximum resident set size") comes from
/usr/bin/time. Run at two row counts to see how the peak grows with the data.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

import order_jax  # noqa: E402
from order_jax import config, pipeline  # noqa: E402
from order_jax.data import dataset as ds  # noqa: E402


def main(rows: int) -> None:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(rows + 1, 4)).astype(np.float32)
    timeouts = np.zeros(rows, bool)
    timeouts[::300] = True
    data = ds.from_arrays({"observations": obs[:-1], "next_observations": obs[1:],
                           "actions": rng.uniform(-1, 1, (rows, 2)).astype(np.float32),
                           "rewards": np.zeros(rows, np.float32), "terminals": np.zeros(rows, bool),
                           "timeouts": timeouts})
    cfg = config.preset("quick", env="maze2d-umaze", seeds=(0, 1, 2))
    inits = pipeline.phase_inits(cfg, data)
    vq_state = inits["vq"][0](jax.random.split(jax.random.PRNGKey(0), 3), {})
    head = jax.block_until_ready(inits["head"][1]({"vq": vq_state}))
    print(order_jax.__file__, rows, tuple(head.observations.shape), flush=True)


if __name__ == "__main__":
    main(int(sys.argv[1]))
