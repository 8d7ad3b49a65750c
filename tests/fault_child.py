"""Runs train.py in this process and SIGKILLs it at one chosen point (tests/test_fault_injection.py).

    python tests/fault_child.py '{"kind": "append", "n": 3}' -- TRAIN.PY ARGS...

kinds (the n-th such event of this process, counting from 1):
  append      run_log.Log.append: half of the JSON line written and flushed, then the kill
  commit      an os.rename / os.replace into checkpoints/ (orbax committing a checkpoint it
              has written in full): killed before the rename
  save        orbax CheckpointManager.save: killed `delay` seconds into the save from another
              thread, or as it returns if it is quicker
  write       order_jax.atomic.replacing of a path containing `match` (a policy file,
              summary.json, config.json): the temporary file written, killed before the rename
  none        no kill here (the test kills the process from outside at a random time)
"""

import contextlib
import json
import os
import signal
import sys
import threading
from pathlib import Path


def kill():
    os.kill(os.getpid(), signal.SIGKILL)


def install(spec: dict) -> None:
    kind, n = spec["kind"], int(spec.get("n", 1))
    count = [0]

    def due() -> bool:
        count[0] += 1
        return count[0] == n

    if kind == "append":
        from order_jax import run_log

        def append(self, row):
            if due():
                line = json.dumps(row, sort_keys=True) + "\n"
                with open(self.path, "a") as f:
                    f.write(line[: len(line) // 2])
                    f.flush()
                    os.fsync(f.fileno())
                kill()
            return original(self, row)

        original = run_log.Log.append
        run_log.Log.append = append
    elif kind == "commit":
        def wrap(fn):
            def renamed(src, dst, *a, **kw):
                if "/checkpoints/" in os.fspath(dst) and due():
                    kill()
                return fn(src, dst, *a, **kw)
            return renamed

        os.rename, os.replace = wrap(os.rename), wrap(os.replace)
    elif kind == "save":
        import orbax.checkpoint as ocp

        def save(self, *a, **kw):
            if not due():
                return original(self, *a, **kw)
            threading.Timer(float(spec["delay"]), kill).start()
            result = original(self, *a, **kw)
            self.wait_until_finished()
            kill()
            return result

        original = ocp.CheckpointManager.save
        ocp.CheckpointManager.save = save
    elif kind == "write":
        from order_jax import atomic

        @contextlib.contextmanager
        def replacing(path, *a, **kw):
            with original(path, *a, **kw) as tmp:
                yield tmp
                if spec["match"] in os.fspath(path) and due():
                    kill()

        original = atomic.replacing
        atomic.replacing = replacing
    elif kind != "none":
        raise SystemExit(f"fault_child.py: unknown kind {kind!r}")


if __name__ == "__main__":
    spec, sep, *args = sys.argv[1:]
    assert sep == "--"
    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root))
    install(json.loads(spec))
    import importlib.util

    module_spec = importlib.util.spec_from_file_location("train_script", root / "train.py")
    train = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(train)
    sys.exit(train.main(args))
