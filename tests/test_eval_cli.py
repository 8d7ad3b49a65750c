"""eval.py end to end on a tiny run directory (random IQL actors saved with save_policy), its
argument errors, and sharded = unsharded on the real MJX physics: the same sweep run with 2
host devices and with 1 must give bitwise-identical returns (each run is a fresh process,
because the XLA device count is fixed when JAX starts).

The env is maze2d-umaze-dense: nothing here depends on which env is stepped, and its point
mass compiles in about half the time of hopper's MJX program and runs ~400x faster at the
tests' XLA optimisation level 0 (8 x 50 steps: 5.9 s + 0.02 s against 10.5 s + 6.9 s). The
dense reward makes every episode's return differ. The hopper path through eval.py is
tests/test_chunk_eval.py's."""

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from order_jax import iql, policy_io
from order_jax.envs import get_spec
from script_modules import load_script

ROOT = Path(__file__).resolve().parents[1]
CFG = iql.IQLConfig(hidden=(16, 16))
ENV = get_spec("maze2d-umaze-dense")


def random_policy_run(run: Path, env: str) -> Path:
    """A run directory holding one random IQL actor for `env`, saved as `oracle` and `iql_fz`."""
    spec = get_spec(env)
    actor = iql.init(jax.random.PRNGKey(0), CFG, spec.obs_dim, spec.act_dim).actor.params
    for method, fill in (("oracle", "none"), ("iql_fz", "zero")):
        policy_io.save_policy(run, method, "raw", actor, {
            "env": env, "obs_dim": spec.obs_dim, "act_dim": spec.act_dim, "fill": fill,
            "configs": {"iql": policy_io.config_dict(CFG)}})
    return run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return random_policy_run(tmp_path_factory.mktemp("run"), ENV.name)


def _eval(*args, devices=None, timeout=300):
    env = dict(os.environ)
    env["XLA_FLAGS"] = os.environ.get("ORDER_JAX_TEST_XLA_FLAGS", "")  # the child sets its device count
    cmd = [sys.executable, str(ROOT / "eval.py"), *map(str, args)]
    if devices is not None:
        cmd += ["--host-devices", str(devices)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT)


def _main(monkeypatch, *args):
    """eval.main in-process (argument errors need no compile); XLA_FLAGS restored after."""
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    mod = load_script("eval.py")
    try:
        return mod.main([str(a) for a in args])
    except SystemExit as e:
        return e.code


@pytest.mark.parametrize("args, flag", [
    (["--ratios", "0,1.5"], "--ratios"),
    (["--ratios", "0,x"], "--ratios"),
    (["--env", "pogo"], "--env"),
    (["--scenarios", "dynamic,sideways"], "--scenarios"),
    (["--episodes", "0"], "--episodes"),
    (["--methods", "iql_fz,bogus"], "--methods"),
    (["--scenarios", "fixed"], "--fixed-mask"),
    (["--fixed-mask", "1,0,1"], "--fixed-mask"),
    (["--scenarios", "fixed", "--fixed-mask", "1,0,1"], "--fixed-mask"),        # 3 of 4 factors
    (["--scenarios", "fixed", "--fixed-mask", "1,0,1,2"], "--fixed-mask"),
    # Repeated seeds or ratios repeat episodes (a smaller standard error for the same evidence).
    (["--seeds", "0,0"], "--seeds"),
    (["--ratios", "0,0.5,0"], "--ratios"),
    (["--seeds", "-1"], "--seeds"),
    (["--seeds", "4294967296"], "--seeds"),
    (["--methods", ""], "--methods"),
    (["--methods", "iql_fz,iql_fz"], "--methods"),
    (["--proxy-gate", "-0.5"], "--proxy-gate"),
    (["--proxy-gate", "0.5"], "--proxy-gate"),        # no noise-aware ORDER policy in the run
])
def test_bad_arguments_fail_naming_the_flag(run_dir, args, flag, monkeypatch, capsys):
    assert _main(monkeypatch, run_dir, *args) == 2
    err = capsys.readouterr().err
    assert f"error: argument {flag}" in err or f"error: {flag}" in err, err


def test_missing_run_dir_and_env_mismatch(tmp_path, run_dir, monkeypatch, capsys):
    assert _main(monkeypatch, tmp_path / "nope") == 2
    assert "RUN_DIR" in capsys.readouterr().err
    assert _main(monkeypatch, run_dir, "--env", "walker2d", "--methods", "iql_fz") == 2
    assert f"field 'env' is '{ENV.name}'" in capsys.readouterr().err


def _check_args(*args):
    """eval.check_args alone: None when accepted, the exit code when refused."""
    mod = load_script("eval.py")
    p = mod.build_parser()
    try:
        mod.check_args(p, p.parse_args([str(a) for a in args]))
    except SystemExit as e:
        return e.code
    return None


def test_policy_folder_without_spec_is_named_not_dropped(run_dir, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    (run / "policies" / "order").mkdir()
    (run / "policies" / "order" / "params.msgpack").write_bytes(b"cut short")
    for extra in ([], ["--methods", "order,iql_fz"]):
        assert _check_args(run, *extra) == 2
        err = capsys.readouterr().err
        assert f"RUN_DIR: {run / 'policies' / 'order'} has no spec.json" in err and "--resume" in err
    assert _check_args(run, "--methods", "iql_fz") is None      # left out: the others evaluate


def test_out_naming_a_directory_or_a_path_under_a_file_is_refused(run_dir, tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    for out, what in ((tmp_path, "directory"), (tmp_path / "file" / "x.json", "file")):
        assert _check_args(run_dir, "--out", out) == 2
        assert f"is a {what}, expected a JSON file path" in capsys.readouterr().err


@pytest.mark.slow
def test_end_to_end_and_sharded_equals_unsharded(run_dir, tmp_path):
    common = ["--methods", "iql_fz", "--max-steps", "25", "--episodes", "2", "--seeds", "0,1",
              "--ratios", "0,0.5", "--block-rows", "4"]
    r2 = _eval(run_dir, *common, "--out", tmp_path / "two" / "maze.json", devices=2)
    assert r2.returncode == 0, r2.stderr[-3000:]
    r1 = _eval(run_dir, *common, "--out", tmp_path / "one" / "maze.json", devices=1)
    assert r1.returncode == 0, r1.stderr[-3000:]

    assert "compiling sweep program" in r2.stdout and "env-steps/s" in r2.stdout   # progress
    assert f"{ENV.name} — dynamic" in r2.stdout and f"{ENV.name} — reduction" in r2.stdout  # the table
    two = json.loads((tmp_path / "two" / "maze.json").read_text())
    one = json.loads((tmp_path / "one" / "maze.json").read_text())
    assert two["devices"] == 2 and one["devices"] == 1
    m2, m1 = two["methods"]["iql_fz"], one["methods"]["iql_fz"]
    ret2, ret1 = np.array(m2["returns"]), np.array(m1["returns"])
    assert ret2.shape == (2, 2, 2, 2)
    np.testing.assert_array_equal(ret2, ret1)            # bitwise: sharding changes nothing
    np.testing.assert_array_equal(np.array(m2["lengths"]), np.array(m1["lengths"]))
    assert len(np.unique(ret2)) > 2                       # the episodes really differ
    assert m2["physics"] == {"iterations": 4, "ls_iterations": 50}   # maze2d: MJX's defaults

    rows = list(csv.DictReader((tmp_path / "two" / "maze.csv").open()))
    assert len(rows) == 4 and {r["scenario"] for r in rows} == {"dynamic", "reduction"}
    row = next(r for r in rows if r["scenario"] == "reduction" and float(r["eta"]) == 0.5)
    np.testing.assert_allclose(float(row["score_mean"]), m2["score_mean"][1][1], atol=1e-3)
    png = (tmp_path / "two" / "maze.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_a_compile_cache_that_cannot_be_made_is_refused_by_both_scripts(run_dir, tmp_path, monkeypatch, capsys):
    """--compile-cache under a file: one line naming the option and the path, exit 2, no run
    directory or result written (train.py refuses before training, eval.py before evaluating)."""
    (tmp_path / "file").write_text("x")
    bad = tmp_path / "file" / "cache"
    out = tmp_path / "out" / "maze.json"
    assert _main(monkeypatch, run_dir, "--methods", "iql_fz", "--compile-cache", bad, "--out", out) == 2
    err = capsys.readouterr().err
    assert f"eval.py: error: --compile-cache: {bad}: cannot hold the compilation cache" in err
    assert not out.parent.exists()

    train = load_script("train.py")
    assert train.main(["--preset", "tiny", "--compile-cache", str(bad), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert f"train.py: error: --compile-cache: {bad}: cannot hold the compilation cache" in err
    assert not (tmp_path / "run").exists()
