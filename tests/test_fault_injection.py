"""kill -9 a tiny training run (train.py --preset tiny) at random points, resume it, and
compare the final policies byte for byte with an uninterrupted run.

Points (drawn with a seeded generator; tests/fault_child.py does the in-process ones):
during the compile of the first phase or of the head, during the raw phase's last chunk /
checkpoint / the proxy's compile (killed from outside after a random delay); half-way
through a metrics.jsonl append; a checkpoint fully written but not committed; in the middle
of a checkpoint save; a policy file, summary.json or config.json written to its temporary
file but not renamed. After each kill `train.py --resume` (or, when the kill came before
config.json existed, the plain command again) must finish with exit 0 and leave the same
policy bytes, and the same per-chunk metrics, as the uninterrupted run.

The uninterrupted run and the killed ones are subprocesses (a SIGKILL needs its own process);
they share the session's JAX compilation cache (conftest), filled by the uninterrupted run,
so a killed run does not compile again, except the runs killed during a compile, which run
without it so that they do compile. Each resume runs train.main in this process with the
children's XLA flags (conftest): it reads only what the killed process left on disk, and one
compile of the tiny preset here (read from the same cache) serves every resume instead of a
process launch each. The data are tests/test_pipeline.py's, so its tiny-preset run reuses
these programs. The slow test runs one point of each of the 9 kinds (a kill costs a process
launch, so each extra point adds about 20 s to the suite), the other 2 in the raw phase.
"""

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import without_compile_cache
from script_modules import load_script
from order_jax.data.synthetic import write_synthetic

ROOT = Path(__file__).resolve().parents[1]
CHILD = Path(__file__).with_name("fault_child.py")
TIMEOUT = 600


def env(cache, use_cache=True):
    """The children's environment: the session's compilation cache (conftest; `cache` when
    there is none), every program stored, or no cache at all."""
    e = dict(os.environ, JAX_PLATFORMS="cpu")
    e["XLA_FLAGS"] = os.environ.get("ORDER_JAX_TEST_XLA_FLAGS", "")
    if not use_cache:
        return without_compile_cache(e)
    e.setdefault("JAX_COMPILATION_CACHE_DIR", str(cache))
    e.update(JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return e


def train_args(data, out, phases=None):
    return ["--preset", "tiny", "--dataset", str(data), "--seeds", "0", "--out", str(out)] + (
        ["--phases", phases] if phases else [])


def run(args, cache, spec=None, trigger=None, delay=0.0, use_cache=True):
    """train.py (through fault_child.py when `spec`) in a subprocess; with `trigger`, SIGKILLed
    `delay` s after a stdout line starting with it. Returns (returncode, stdout + stderr)."""
    cmd = ([sys.executable, str(CHILD), json.dumps(spec), "--"] if spec else
           [sys.executable, str(ROOT / "train.py")]) + args
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env(cache, use_cache), cwd=ROOT)
    lines, timer = [], None
    for line in proc.stdout:
        lines.append(line)
        if trigger and timer is None and line.startswith(trigger):
            timer = threading.Timer(delay, proc.send_signal, (signal.SIGKILL,))
            timer.start()
    proc.wait(timeout=TIMEOUT)
    return proc.returncode, "".join(lines)


def resume_here(args):
    """train.main(args) in this process: (exit code, what it printed)."""
    train = load_script("train.py")
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        try:
            code = train.main(args)
        except SystemExit as e:
            code = e.code
    return code, out.getvalue()


def is_temporary(path):
    """A temporary file of order_jax.atomic (.NAME.XXXX.tmp): a kill between writing and
    renaming it leaves it behind, beside the file it was to replace; nothing reads it."""
    return path.name.startswith(".") and path.name.endswith(".tmp")


def policy_bytes(run_dir):
    """{relative path: bytes} of every file under RUN_DIR/policies but temporary ones."""
    root = Path(run_dir) / "policies"
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and not is_temporary(p)}


def chunk_metrics(run_dir):
    rows = [json.loads(x) for x in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]
    return [(r["phase"], r["chunk"], r["metrics"]) for r in rows]


# (kind, details): the tiny preset has 2 chunks per phase, a checkpoint after each (8 saves,
# 8 log rows) and 5 policies of 2 files each.
def points(rng):
    """One kill point of each kind, its details (delay, which write) drawn from `rng`."""
    menu = [
        lambda: {"trigger": "[data]", "delay": rng.uniform(0, 1.5), "use_cache": False},   # vq compile
        lambda: {"trigger": "[vq] step 40/40", "delay": rng.uniform(0, 1.0), "use_cache": False},  # head compile
        lambda: {"trigger": "[raw] step 20/40", "delay": rng.uniform(0, 2.0)},  # raw chunk, save, proxy compile
        lambda: {"spec": {"kind": "append", "n": int(rng.integers(1, 9))}},
        lambda: {"spec": {"kind": "commit", "n": int(rng.integers(1, 9))}},
        lambda: {"spec": {"kind": "save", "n": int(rng.integers(1, 9)), "delay": rng.uniform(0, 0.05)}},
        lambda: {"spec": {"kind": "write", "match": "/policies/", "n": int(rng.integers(1, 11))}},
        lambda: {"spec": {"kind": "write", "match": "summary.json"}},
        lambda: {"spec": {"kind": "write", "match": "config.json"}},
    ]
    return [draw() for draw in menu]


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    # the data of tests/test_pipeline.py (same shapes, so the same compiled programs serve both)
    write_synthetic(root / "data.hdf5")
    return root, root / "data.hdf5", root / "jax-cache"


def reference(shared, phases=None):
    root, data, cache = shared
    ref = root / f"ref-{phases or 'all'}"
    if not ref.exists():
        code, out = run(train_args(data, ref, phases), cache)
        assert code == 0, out[-3000:]
    return ref


def kill_and_resume(shared, i, point, phases=None):
    root, data, cache = shared
    ref, out = reference(shared, phases), root / f"killed-{i}"
    args = train_args(data, out, phases)
    code, log = run(args, cache, spec=point.get("spec"), trigger=point.get("trigger"),
                    delay=point.get("delay", 0.0), use_cache=point.get("use_cache", True))
    assert code == -signal.SIGKILL, (point, code, log[-2000:])   # the point was reached
    again = args + (["--resume"] if (out / "config.json").exists() else [])
    code, log = resume_here(again)
    assert code == 0, (point, log[-3000:])
    assert set(policy_bytes(out)) == set(policy_bytes(ref)) and policy_bytes(out) == policy_bytes(ref), point
    assert chunk_metrics(out) == chunk_metrics(ref), point
    assert (out / "summary.json").exists() == (phases is None)


@pytest.mark.slow
def test_two_kill_points_in_the_raw_phase_then_resume_give_the_same_policies(shared):
    """The fast tier: only the raw phase (one compile), killed in a log append and while
    writing one of its 6 policy files."""
    rng = np.random.default_rng(0)
    for i, point in enumerate([{"spec": {"kind": "append", "n": int(rng.integers(1, 3))}},
                               {"spec": {"kind": "write", "match": "/policies/", "n": int(rng.integers(1, 7))}}]):
        kill_and_resume(shared, f"raw-{i}", point, phases="raw")


@pytest.mark.slow
def test_a_kill_point_of_every_kind_then_resume_gives_the_same_policies(shared):
    for i, point in enumerate(points(np.random.default_rng(21))):
        t = time.time()
        kill_and_resume(shared, i, point)
        print(f"point {i}: {point} ok in {time.time() - t:.0f} s")
