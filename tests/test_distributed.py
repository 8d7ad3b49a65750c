"""Several processes as one job (jax.distributed, order_jax.distributed) on the CPU backend:
local processes, the coordinator on 127.0.0.1 with a free port, gloo collectives.

The fast cases check the launch options and the cross-process helpers (a gather of values of
different sizes, a global array placed from host data and fetched back) against hand-written
values. The slow ones run eval.py and train.py as 2 processes and as 1 and compare their
outputs with `==`:
  * the sweep: a row's float32 result could depend on its slot in MJX's vmapped step
    (docs/EVAL.md, "A finding"; evaluate.SLOT_PAD removes that), and the layouts give every
    row the same slot and step anyway, by construction:
    the rows are put in one fixed order and cut into queues of --queue-rows rows, each queue
    is a fresh slot-refilling loop on one device, and which device (or process) runs a queue
    does not enter its loop. With the same --block-rows and --queue-rows, 2 processes of one
    device each and 1 process of one device run the same queues, so the returns must be equal.
    Three queues make both processes run rows.
  * training: each process trains a block of the seeds, vmapped over its block, with the
    program a one-process run of that block runs; the 2-process run must write, byte for byte,
    the policy files one-process runs of its blocks write.
The sweep steps maze2d-umaze-dense, not hopper: the layout argument holds for any env, and the
point mass compiles in about half the time and runs ~400x faster at the tests' XLA level 0
(tests/test_eval_cli.py); hopper's slot effect and SLOT_PAD are tests/test_evaluate.py's.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from order_jax import distributed
from order_jax.envs import get_spec

ROOT = Path(__file__).resolve().parents[1]
MAZE = get_spec("maze2d-umaze-dense")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_") or k == "JAX_PLATFORMS"}
    env["XLA_FLAGS"] = os.environ.get("ORDER_JAX_TEST_XLA_FLAGS", "")  # the child sets its device count
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])  # tests/ children too
    return env


def _run_job(commands: list[list[str]], timeout: float = 900) -> list[subprocess.CompletedProcess]:
    """Starts every command at once (the processes of one job) and waits for all of them."""
    procs = [subprocess.Popen([sys.executable, *map(str, c)], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
             for c in commands]
    out = []
    try:
        for c, p in zip(commands, procs):
            stdout, stderr = p.communicate(timeout=timeout)
            out.append(subprocess.CompletedProcess(c, p.returncode, stdout, stderr))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return out


def _job(script: str, args: list, n: int, extra=lambda i: []) -> list[subprocess.CompletedProcess]:
    """`script` as an n-process job: the same args, plus each process's launch options."""
    if n == 1:
        return _run_job([[ROOT / script, *args, *extra(0)]])
    coord = f"127.0.0.1:{_free_port()}"
    return _run_job([[ROOT / script, *args, "--coordinator", coord, "--num-processes", n,
                      "--process-id", i, *extra(i)] for i in range(n)])


def _ok(results):
    for r in results:
        assert r.returncode == 0, r.stderr[-3000:]


# ----------------------------------------------------------------------------- fast


def _launch(coordinator=None, n=None, i=None):
    return distributed.launch_from_args(argparse.Namespace(
        coordinator=coordinator, num_processes=n, process_id=i))


def test_launch_options_are_checked_naming_the_option():
    assert _launch() is None and _launch(None, "1", "0") is None        # one process
    assert _launch("h:1234", "2", "1") == distributed.Launch("h:1234", 2, 1)
    assert _launch("auto") == distributed.Launch("auto", None, None)   # the cluster says
    for args, flag in [(("h:1234", "2", "2"), "--process-id"), (("h:1234", "2", None), "--process-id"),
                       (("h:1234", None, "0"), "--num-processes"),
                       ((None, "2", "0"), "--coordinator"), (("h", "2", "0"), "--coordinator"),
                       (("h:99999", "2", "0"), "--coordinator"), (("h:1", "x", "0"), "--num-processes"),
                       (("h:1", "0", "0"), "--num-processes"), ((None, None, "1"), "--process-id")]:
        with pytest.raises(ValueError, match=f"^{flag}: "):
            _launch(*args)


def test_seed_blocks_are_contiguous_and_cover_the_seeds_once():
    seeds = (3, 1, 4, 5, 9)
    blocks = [distributed.share(seeds, i, 2) for i in range(2)]
    assert blocks == [(3, 1, 4), (5, 9)]                                 # by hand
    assert [distributed.share(seeds, i, 5) for i in range(5)] == [(s,) for s in seeds]
    assert [distributed.Processes(i, 3).offset(seeds) for i in range(3)] == [0, 2, 4]
    with pytest.raises(ValueError, match="every process needs at least one"):
        distributed.share((0, 1), 0, 3)


def test_host_checkpoints_round_trip_keep_two_and_refuse_another_shape(tmp_path):
    from order_jax.host_checkpoints import HostCheckpoints

    state = {"w": np.arange(6, dtype=np.float32).reshape(2, 3), "step": (np.int32(7), np.uint32([1, 2]))}
    store = HostCheckpoints(tmp_path / "vq")
    for step in (20, 40, 60):
        store.save(step, {**state, "w": state["w"] + step})
    assert store.all_steps() == [40, 60] and store.latest_step() == 60      # two kept
    back = store.restore(40, state)
    np.testing.assert_array_equal(back["w"], state["w"] + 40)
    assert back["w"].dtype == np.float32 and back["step"][1].tolist() == [1, 2]
    with pytest.raises(ValueError, match="array 2: float32\\[2, 3\\], expected float32\\[3, 2\\]"):
        store.restore(60, {**state, "w": np.zeros((3, 2), np.float32)})


def test_two_processes_gather_and_fetch():
    coord = f"127.0.0.1:{_free_port()}"
    results = _run_job([[ROOT / "tests" / "distributed_child.py", coord, 2, i] for i in range(2)],
                       timeout=120)
    _ok(results)
    got = [json.loads(r.stdout.strip().splitlines()[-1]) for r in results]
    host = (np.arange(12, dtype=np.float32).reshape(4, 3) * 1.5 * 2).tolist()
    for i, g in enumerate(got):
        assert g["process"] == [i, 2] and g["devices"] == 4 and g["local_devices"] == 2
        assert g["gathered"] == [{"index": 0, "items": [0, 1], "x": 0.1},
                                 {"index": 1, "items": [0, 1, 2], "x": 0.1}]
        assert not g["addressable"] and g["fetched"] == host   # half of it computed elsewhere
    assert [g["share"] for g in got] == [[10, 11], [12]] and [g["offset"] for g in got] == [0, 2]


def test_cli_refusals_name_the_option(tmp_path, capsys):
    # parse-time checks: no JAX computation, no coordinator contacted
    sys.path.insert(0, str(ROOT))
    try:
        import train as train_script
    finally:
        sys.path.remove(str(ROOT))
    for argv, flag in [(["--seeds", "0", "--coordinator", "h:1", "--num-processes", "2",
                         "--process-id", "0", "--out", str(tmp_path / "r")], "--seeds"),
                       (["--seeds", "0,1", "--coordinator", "h:1", "--num-processes", "2",
                         "--process-id", "0"], "--out"),
                       (["--seeds", "0,1", "--num-processes", "2"], "--coordinator")]:
        with pytest.raises(SystemExit) as e:
            train_script.parse_args(argv)
        assert e.value.code == 2 and f"error: {flag}: " in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


# ----------------------------------------------------------------------------- slow


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    from test_eval_cli import random_policy_run

    return random_policy_run(tmp_path_factory.mktemp("run"), MAZE.name)


@pytest.mark.slow
def test_two_process_sweep_returns_equal_one_process_sweep(run_dir, tmp_path):
    sweep = ["--methods", "iql_fz", "--max-steps", "25", "--episodes", "2", "--seeds", "0,1",
             "--ratios", "0,0.5", "--block-rows", "2", "--queue-rows", "4", "--host-devices", "1",
             "--compile-cache", "off"]
    one = tmp_path / "one" / "maze.json"
    _ok(_job("eval.py", [run_dir, *sweep, "--out", one], 1))
    # each process names its own --out: only process 0's may appear
    two = _job("eval.py", [run_dir, *sweep], 2, lambda i: ["--out", tmp_path / f"two-{i}" / "maze.json"])
    _ok(two)
    assert f"{MAZE.name} — dynamic" in two[0].stdout and MAZE.name not in two[1].stdout
    assert not (tmp_path / "two-1").exists()
    a, b = (json.loads(p.read_text()) for p in (tmp_path / "two-0" / "maze.json", one))
    assert (a["processes"], a["devices"], b["processes"], b["devices"]) == (2, 2, 1, 1)
    ma, mb = a["methods"]["iql_fz"], b["methods"]["iql_fz"]
    # 12 rows (η = 0 runs once for both scenarios) in 3 queues of 4: 3 calls, or 2 on 2 processes
    assert ma["timings"]["calls"] == 2 and mb["timings"]["calls"] == 3
    ra, rb = np.array(ma["returns"]), np.array(mb["returns"])
    assert ra.shape == (2, 2, 2, 2) and len(np.unique(ra)) > 8           # the episodes differ
    assert ra.tolist() == rb.tolist()                                    # ==, episode by episode
    assert ma["lengths"] == mb["lengths"] and ma["nonfinite"] == mb["nonfinite"]
    for f in (".csv", ".png"):
        assert (tmp_path / "two-0" / f"maze{f}").stat().st_size > 0


def _policy_bytes(run: Path) -> dict:
    """Every policy file a run wrote (RUN/policies, RUN/seed-*/policies), as bytes."""
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*"))
            if p.is_file() and "policies" in p.relative_to(run).parts}


def _rows(run: Path) -> list:
    """metrics.jsonl without its timings (those differ between any two runs)."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in ("seconds", "steps_per_s")} for r in rows]


@pytest.mark.slow
def test_two_process_training_writes_what_one_process_writes_for_each_block(tmp_path):
    """Process i trains its block of the seeds with the very program a one-process run of that
    block runs, so each seed's policy files are those of a one-process run of its block. (Not
    those of a one-process run of every seed: XLA:CPU compiles the seed-vmapped program
    differently for another number of seeds, and float32 rounding follows; docs/SCALING.md.)"""
    from order_jax import config, pipeline
    from order_jax.data.synthetic import write_synthetic

    data = tmp_path / "synthetic.hdf5"
    write_synthetic(data)
    base = ["--preset", "tiny", "--dataset", data]
    blocks = {s: tmp_path / f"alone-{s}" for s in (0, 1)}     # one-process runs of each block
    _ok(_run_job([[ROOT / "train.py", *base, "--seeds", s, "--out", out] for s, out in blocks.items()]))
    two = tmp_path / "two"
    _ok(_job("train.py", [*base, "--seeds", "0,1", "--out", two], 2))

    def expected():
        # a one-seed run keeps its policies in RUN/policies; a several-seed run in
        # RUN/seed-<s>/policies, and the first seed's also in RUN/policies
        out = {}
        for folder, seed in (("policies", 0), ("seed-0/policies", 0), ("seed-1/policies", 1)):
            out.update({f"{folder}/{k.split('/', 1)[1]}": v
                        for k, v in _policy_bytes(blocks[seed]).items()})
        return out

    ref = expected()
    assert len(ref) == 3 * 10                        # 5 methods x (spec.json, params.msgpack)
    assert _policy_bytes(two) == ref                 # byte for byte
    alone = [_rows(blocks[s]) for s in (0, 1)]
    merged = [{**a, "metrics": {k: a["metrics"][k] + b["metrics"][k] for k in a["metrics"]}}
              for a, b in zip(*alone)]
    assert _rows(two) == merged                      # process 0 logged both seeds' metrics
    assert (two / "summary.json").exists()
    assert json.loads((two / "config.json").read_text())["seeds"] == [0, 1]
    ckpt = two / "checkpoints"
    assert sorted(p.name for p in ckpt.iterdir() if p.is_dir()) == ["process-0-of-2", "process-1-of-2"]

    # A kill can leave one process a checkpoint behind: both resume at the step both have.
    shutil.rmtree(ckpt / "process-1-of-2" / "proxy" / "40")
    resumed = _job("train.py", [*base, "--seeds", "0,1", "--out", two, "--resume"], 2)
    _ok(resumed)
    assert "resuming there" in resumed[0].stdout and "resumed at step 20" in resumed[1].stdout
    assert _policy_bytes(two) == ref and _rows(two) == merged
    # Another process count cannot resume these checkpoints.
    cfg = config.preset("tiny", dataset=str(data), seeds=(0, 1))
    with pytest.raises(pipeline.CheckpointError, match="written by 2 process"):
        pipeline.train(cfg, two, resume=True, log=lambda s: None)
