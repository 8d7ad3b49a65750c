"""order_jax.data: dataset files (formats), on-device transitions/episodes (dataset), and
behaviour-data collection in MJX (collect).

Readers/writer: ``read_dataset``, ``read_d4rl``, ``read_minari``, ``write_dataset``,
``DatasetError``. Device data: ``Transitions``, ``from_arrays``, ``sample_batch``,
``make_episodes``, ``sample_windows``, ``scale_rewards``, ``episode_returns``, ``dataset_stats``.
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
