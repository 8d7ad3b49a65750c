"""order_jax.data: dataset files (formats), on-device transitions/episodes (dataset), and
behaviour data made in MJX: the `collect` command (collect), behaviour-policy training (ppo,
sac; files and scoring in behaviour), recording (recording), a synthetic test file (synthetic).

Readers/writer: ``read_dataset``, ``read_d4rl``, ``read_minari``, ``write_dataset``,
``DatasetError``. Device data: ``Transitions``, ``from_arrays``, ``sample_batch``,
``make_episodes``, ``sample_windows``, ``scale_rewards``, ``reward_scale``, ``episode_ends``,
``episode_bounds``, ``episode_returns``, ``dataset_stats``.
"""

from order_jax.data.formats import (
    DatasetError,
    detect_format,
    read_d4rl,
    read_dataset,
    read_minari,
    read_own,
    validate_arrays,
    write_dataset,
)
from order_jax.data.dataset import (
    Episodes,
    Transitions,
    Windows,
    dataset_stats,
    episode_bounds,
    episode_ends,
    episode_returns,
    from_arrays,
    make_episodes,
    reward_scale,
    sample_batch,
    sample_windows,
    scale_rewards,
)
