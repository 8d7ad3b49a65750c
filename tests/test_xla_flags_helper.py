"""order_jax.xla_flags.set_flag on hand-written XLA_FLAGS strings: a flag already there is
kept unless overridden, an override replaces every occurrence, other flags stay."""

from order_jax import xla_flags


def test_set_flag_adds_keeps_and_overrides(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--a=1  --xla_force_host_platform_device_count=3 --b")
    xla_flags.set_host_devices(8, override=False)
    assert xla_flags.get_flag("xla_force_host_platform_device_count") == "3"
    xla_flags.set_host_devices(2)
    import os

    assert os.environ["XLA_FLAGS"] == "--a=1 --b --xla_force_host_platform_device_count=2"
    xla_flags.single_thread_eigen()
    assert os.environ["XLA_FLAGS"].endswith(" --xla_cpu_multi_thread_eigen=false")
    assert xla_flags.get_flag("b") == "" and xla_flags.get_flag("a") == "1"


def test_a_longer_flag_name_is_not_taken_for_a_shorter_one(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen_extra=true")
    assert xla_flags.get_flag("xla_cpu_multi_thread_eigen") is None
    monkeypatch.delenv("XLA_FLAGS")
    xla_flags.disable_concurrency_scheduler()
    import os

    assert os.environ["XLA_FLAGS"] == "--xla_cpu_enable_concurrency_optimized_scheduler=false"
