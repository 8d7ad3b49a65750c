"""Bad inputs and faults against train.py and the pipeline: each is a clear error (exit 2,
one line naming the option or file, nothing half-written) or is recovered from.

Cases: a dataset changed between calls on one run (refused, both fingerprints shown) and the
same data under another path (accepted); a config that differs (both values shown); a
one-episode dataset; observations of 3e38 (a diverging run, marked failed, and what a rerun
then says); out-of-range --seeds / --host-devices; --out naming a file; a corrupt newest
checkpoint (fallback) and no intact one (a short message naming the folder); what train.py
reports about the reader. The kill -9 fault injection is in test_fault_injection.py.
"""

import dataclasses
import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from order_jax import config, pipeline
from order_jax.data import formats
from script_modules import load_script


def train_script():
    return load_script("train.py")


def main(*args):
    """train.main in-process; argparse errors (SystemExit) become their exit code."""
    try:
        return train_script().main([str(a) for a in args])
    except SystemExit as e:
        return e.code


def synthetic(n=240, episodes=4, obs_dim=11, act_dim=3, seed=0, scale=1.0):
    """Random episodes of equal length that end in timeouts, with different returns."""
    rng = np.random.default_rng(seed)
    obs = (rng.normal(size=(n + 1, obs_dim)) * scale).astype(np.float32)
    ends = np.zeros(n, bool)
    ends[n // episodes - 1::n // episodes] = True
    return dict(observations=obs[:-1], next_observations=obs[1:], terminals=np.zeros(n, bool),
                actions=np.tanh(rng.normal(size=(n, act_dim))).astype(np.float32),
                rewards=rng.normal(size=n).astype(np.float32), timeouts=ends)


def write(path, arrays, **meta):
    formats.write_dataset(str(path), arrays, {"env": "hopper", **meta})
    return path


def tiny(path, **kw):
    """The tiny preset on `path`, one seed, every chunk checkpointed (so two are kept)."""
    return config.preset("tiny", dataset=str(path), seeds=(0,), **kw)


def quiet(_line):
    pass


@pytest.fixture(scope="module")
def vq_run(tmp_path_factory):
    """A run whose vq phase is complete (two chunks, both checkpointed)."""
    root = tmp_path_factory.mktemp("vqrun")
    data = write(root / "data.hdf5", synthetic())
    run = root / "run"
    pipeline.train(tiny(data), run, log=quiet, phases=("vq",))
    return data, run


def copy_run(vq_run, tmp_path):
    data, run = vq_run
    shutil.copy(data, tmp_path / "data.hdf5")
    shutil.copytree(run, tmp_path / "run")
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    cfg["dataset"] = str(tmp_path / "data.hdf5")            # as if trained on the copy
    (tmp_path / "run" / "config.json").write_text(json.dumps(cfg))
    return tmp_path / "data.hdf5", tmp_path / "run"


def snapshot(folder):
    """{relative path: bytes} of every file under `folder` (folders too, as None)."""
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None)
            for p in sorted(Path(folder).rglob("*"))}


# ------------------------------------------------------------------ dataset fingerprint


def test_config_json_records_the_fingerprint_of_the_arrays(vq_run):
    data, run = vq_run
    saved = json.loads((run / "config.json").read_text())
    fp = saved["dataset_fingerprint"]
    arrays, _ = formats.read_dataset(str(data))
    import hashlib

    h = hashlib.sha256()               # recomputed here from the file's arrays, key by key
    for k in sorted(formats.SCHEMA_KEYS):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}|{a.dtype.str}|{a.shape}|".encode() + a.tobytes())
    assert fp == {"sha256": h.hexdigest(), "transitions": 240, "episodes": 4, "obs_dim": 11,
                  "act_dim": 3, "file_bytes": os.path.getsize(data)}
    assert pipeline.read_run_config(run)[1] == fp


def test_dataset_replaced_in_place_is_refused_on_resume_showing_both_fingerprints(vq_run, tmp_path):
    data, run = copy_run(vq_run, tmp_path)
    before, files = (run / "config.json").read_text(), snapshot(run)
    write(data, synthetic(seed=1))                       # same sizes and counts, other values
    with pytest.raises(pipeline.CheckpointError) as info:
        pipeline.train(tiny(data), run, resume=True, log=quiet, phases=("raw",))
    msg = str(info.value)
    old = json.loads(before)["dataset_fingerprint"]["sha256"]
    new = pipeline.load_data(tiny(data))[1]["fingerprint"]["sha256"]
    assert "differs in sha256" in msg and f"run: sha256 {old[:16]}" in msg and f"sha256 {new[:16]}" in msg
    assert "\n" not in msg
    assert snapshot(run) == files                          # nothing written


def test_same_file_by_a_relative_path_or_a_copy_is_accepted(vq_run, tmp_path, monkeypatch):
    data, run = copy_run(vq_run, tmp_path)
    before = (run / "config.json").read_text()
    monkeypatch.chdir(tmp_path)
    lines = []
    got = pipeline.train(tiny("data.hdf5"), run, resume=True, log=lines.append, phases=("vq",))
    assert got["pending"] == ["head", "raw", "proxy"]
    assert any("holds the same arrays" in line for line in lines), lines
    shutil.copy(data, tmp_path / "renamed.hdf5")
    pipeline.train(tiny("renamed.hdf5"), run, resume=True, log=quiet, phases=("vq",))
    assert (run / "config.json").read_text() == before      # the run keeps its recorded path


def test_changed_config_shows_both_values(vq_run, tmp_path):
    data, run = copy_run(vq_run, tmp_path)
    cfg = tiny(data)
    other = dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, expectile=0.9))
    with pytest.raises(pipeline.CheckpointError, match=r"fields differ: head\.expectile \(run: 0\.7, now: 0\.9\)"):
        pipeline.train(other, run, resume=True, log=quiet)


def test_run_without_a_fingerprint_compares_paths_showing_both(vq_run, tmp_path):
    data, run = copy_run(vq_run, tmp_path)
    saved = json.loads((run / "config.json").read_text())
    saved.pop("dataset_fingerprint")
    (run / "config.json").write_text(json.dumps(saved))
    shutil.copy(data, tmp_path / "other.hdf5")
    with pytest.raises(pipeline.CheckpointError,
                       match=r"fields differ: dataset \(run: '.*data\.hdf5', now: '.*other\.hdf5'\)"):
        pipeline.train(tiny(tmp_path / "other.hdf5"), run, resume=True, log=quiet, phases=("vq",))
    pipeline.train(tiny(data), run, resume=True, log=quiet, phases=("vq",))   # same path: recorded now
    assert pipeline.read_run_config(run)[1]["transitions"] == 240


# ------------------------------------------------------------------ corrupt checkpoints


def _garble(step_dir):
    for f in Path(step_dir).rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")


def _restored(run, phase, step):
    import orbax.checkpoint as ocp

    with ocp.CheckpointManager((run / "checkpoints" / phase).absolute()) as m:
        import jax

        return [np.asarray(x) for x in jax.tree.leaves(m.restore(step))]


def test_corrupt_newest_checkpoint_falls_back_to_the_intact_one(vq_run, tmp_path):
    data, run = copy_run(vq_run, tmp_path)
    want = _restored(run, "vq", 40)
    _garble(run / "checkpoints" / "vq" / "40")
    (run / "checkpoints" / "vq" / "40" / "extra").mkdir(exist_ok=True)
    lines = []
    pipeline.train(tiny(data), run, resume=True, log=lines.append, phases=("vq",))
    text = "\n".join(lines)
    assert "checkpoint at step 40 cannot be restored" in text
    assert "falling back to the intact checkpoint at step 20" in text and "resumed at step 20" in text
    assert (run / "checkpoints" / "vq.corrupt" / "40").is_dir()
    for a, b in zip(_restored(run, "vq", 40), want, strict=True):   # the redone chunk: same bytes
        np.testing.assert_array_equal(a, b)
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["chunk"] for r in rows] == [0, 1]


def test_no_intact_checkpoint_is_a_short_error_naming_the_folder(vq_run, tmp_path, capsys):
    data, run = copy_run(vq_run, tmp_path)
    for step in ("20", "40"):
        _garble(run / "checkpoints" / "vq" / step)
    code = main("--preset", "tiny", "--dataset", data, "--seeds", "0", "--out", run, "--resume", "--phases", "vq")
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and len(err) < 700, err
    assert f"{run / 'checkpoints' / 'vq'}: no intact vq checkpoint (steps 40, 20" in err
    assert "delete that folder" in err and "tensorstore" not in err.lower() and "{" not in err


# ------------------------------------------------------------------ bad data


def test_one_episode_dataset_is_a_dataset_error_and_writes_nothing(tmp_path, capsys):
    arrays = synthetic(n=60, episodes=1)
    data = write(tmp_path / "one.hdf5", arrays)
    code = main("--preset", "tiny", "--dataset", data, "--out", tmp_path / "run")
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1
    assert f"{data}: field 'rewards': expected episodes with different returns" in err
    assert "got 1 episode(s)" in err and not (tmp_path / "run").exists()


@pytest.mark.slow
def test_observations_of_3e38_mark_the_run_failed_and_a_rerun_says_what_to_do(tmp_path, capsys):
    """Finite but too large for float32 arithmetic: the vq phase's metrics become non-finite.
    The file is a D4RL one without next_observations, so the reader report is checked too."""
    arrays = synthetic()
    arrays["observations"][:, 2] = np.where(arrays["observations"][:, 2] > 0, 3e38, -3e38)
    data = tmp_path / "huge.hdf5"
    with h5py.File(data, "w") as f:
        for k, v in arrays.items():
            if k != "next_observations":
                f.create_dataset(k, data=v)
    run = tmp_path / "run"
    args = ["--preset", "tiny", "--dataset", data, "--seeds", "0", "--out", run]
    code = main(*args)
    out = capsys.readouterr()
    assert code == 2
    # What the reader did: 4 episodes cut by timeouts, 1 row dropped at each (the last is one).
    assert (f"[data] {data} (d4rl): 4 episodes, 236 transitions, obs 11, act 3; next_observations "
            "derived from the next row (4 rows dropped") in out.out
    err = out.err.strip()
    assert len(err.splitlines()) == 1 and "non-finite metrics" in err and "vq phase at chunk 0" in err
    assert "observations 3e+38" in err and "marked the run failed" in err
    failed = json.loads((run / "failed.json").read_text())
    assert failed["phase"] == "vq" and failed["chunk"] == 0
    for again in (args, [*args, "--resume"]):
        assert main(*again) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "this run failed (non-finite metrics" in err
        assert f"delete {run} or choose another --out" in err


# ------------------------------------------------------------------ bad options


@pytest.mark.parametrize("args, flag", [
    (["--seeds", "4294967296"], "--seeds"),
    (["--seeds", "0,-1"], "--seeds"),
    (["--host-devices", "-1"], "--host-devices"),
    (["--host-devices", "0"], "--host-devices"),
])
def test_out_of_range_options_are_refused_before_anything_is_written(args, flag, tmp_path, capsys):
    assert main(*args, "--out", tmp_path / "run") == 2
    err = capsys.readouterr().err
    assert f"argument {flag}" in err or f"error: {flag}" in err, err
    assert not (tmp_path / "run").exists()


def test_out_naming_a_file_is_refused(tmp_path, capsys):
    f = tmp_path / "a-file"
    f.write_text("x")
    for out in (f, f / "run"):
        assert main("--out", out) == 2
        assert f"--out: {f} is a file, expected a run directory" in capsys.readouterr().err
    assert f.read_text() == "x"
    with pytest.raises(pipeline.CheckpointError, match="not a directory"):
        pipeline.train(tiny(write(tmp_path / "d.hdf5", synthetic())), f, log=quiet)
