"""The three-phase pipeline on a tiny synthetic dataset: losses fall,
resume repeats the uninterrupted run, bad runs and checkpoints give clear errors."""

import dataclasses
import json
import shutil

import jax
import numpy as np
import pytest

from order_jax import config, pipeline, run_log
from order_jax.data import formats
from order_jax.data.synthetic import write_synthetic as _write_synthetic


def _cfg(path, **kw):
    """The tiny preset, 3 chunks per phase, 2 seeds; IQL at a higher learning rate so its
    losses move visibly within 60 updates."""
    base = config.preset("tiny", dataset=str(path), seeds=(0, 1))
    fast = dict(actor_lr=1e-3, critic_lr=1e-3, value_lr=1e-3, steps=60)
    return dataclasses.replace(
        base, vq=dataclasses.replace(base.vq, steps=60), head=dataclasses.replace(base.head, **fast),
        raw=dataclasses.replace(base.raw, **fast), proxy=dataclasses.replace(base.proxy, steps=60),
        **kw)


@pytest.fixture(scope="module")
def data_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("data") / "synthetic.hdf5"
    _write_synthetic(path)
    return path


@pytest.fixture(scope="module")
def run_a(data_path, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("runs") / "a"
    summary = pipeline.train(_cfg(data_path), run_dir, log=lambda s: None)
    return run_dir, summary


def _policy_files(run_dir):
    """Every file of the exported policies (params and specs), as bytes."""
    root = run_dir / "policies"
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _rows(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_every_phase_loss_goes_down(run_a):
    run_dir, _ = run_a
    rows = _rows(run_dir)
    keys = {"vq": "vq/loss", "head": "iql/critic_loss", "raw": "iql/critic_loss", "proxy": "proxy/loss"}
    for phase, key in keys.items():
        chunks = [r for r in rows if r["phase"] == phase]
        assert [r["step"] for r in chunks] == [20, 40, 60]
        first, last = np.asarray(chunks[0]["metrics"][key]), np.asarray(chunks[-1]["metrics"][key])
        assert first.shape == (2,)                      # one value per seed
        assert np.all(last < first), (phase, first, last)
        if phase in ("head", "raw"):
            value = [np.asarray(r["metrics"]["iql/value_loss"]) for r in (chunks[0], chunks[-1])]
            assert np.all(value[1] < value[0]), (phase, value)
    # Seeds are different runs, not copies.
    vq_rows = [r for r in rows if r["phase"] == "vq"]
    assert vq_rows[0]["metrics"]["vq/loss"][0] != vq_rows[0]["metrics"]["vq/loss"][1]


def test_run_directory_holds_config_summary_and_policies(run_a):
    run_dir, summary = run_a
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved.pop("dataset_fingerprint") == summary["dataset_fingerprint"]
    assert saved == _cfg(summary["dataset"]).to_dict()
    assert set(summary["wall_seconds"]) == {"vq", "head", "raw", "proxy", "total"}
    from order_jax import policy_io

    loaded = policy_io.load_policies(run_dir)
    assert {"oracle", "order", "iql_fz", "iql_fa"} <= set(loaded)


@pytest.mark.slow
def test_skipping_the_raw_phase_keeps_order_identical(run_a, data_path, tmp_path):
    """A codebook-size sweep skips the raw IQL: ORDER's phases (own keys) give the same metrics,
    only oracle/order are saved, and no raw checkpoint is written."""
    run_dir, summary = run_a
    from order_jax import policy_io

    got = pipeline.train(_cfg(data_path), tmp_path / "k", log=lambda s: None, skip=("raw",))
    assert got["skipped_phases"] == ["raw"] and "raw" not in got["final_metrics"]
    for p in ("vq", "head", "proxy"):
        assert got["final_metrics"][p] == summary["final_metrics"][p]
    assert set(policy_io.load_policies(tmp_path / "k")) == {"oracle", "order"}
    assert not (tmp_path / "k" / "checkpoints" / "raw").exists()
    with pytest.raises(ValueError, match="only the 'raw'"):
        pipeline.train(_cfg(data_path), tmp_path / "k2", skip=("vq",))


@pytest.mark.parametrize("stop,every", [
    (("vq", 1), 1), pytest.param(("head", 0), 1, marks=pytest.mark.slow),
    pytest.param(("proxy", 1), 1, marks=pytest.mark.slow), (("raw", 0), 2)],
    ids=["vq1", "head0", "proxy1", "raw0-every2"])
@pytest.mark.slow
def test_interrupted_then_resumed_equals_uninterrupted(run_a, data_path, tmp_path, stop, every):
    """every=2 stops before the phase's first checkpoint: the resumed run redoes that chunk
    and the log keeps one row per chunk."""
    run_dir, summary = run_a
    cfg = _cfg(data_path, checkpoint_every=every)
    out = tmp_path / "c"
    assert pipeline.train(cfg, out, log=lambda s: None, stop_after=stop) == {"stopped": stop}
    resumed = pipeline.train(cfg, out, resume=True, log=lambda s: None)
    assert resumed["final_metrics"] == summary["final_metrics"]
    assert [r["metrics"] for r in _rows(out)] == [r["metrics"] for r in _rows(run_dir)]
    # and the exported policies are the uninterrupted run's, byte for byte
    want = _policy_files(run_dir)
    assert len(want) >= 8 and _policy_files(out) == want


def test_resume_with_another_config_is_refused(run_a, data_path, tmp_path):
    run_dir, _ = run_a
    out = tmp_path / "d"
    shutil.copytree(run_dir, out)
    other = _cfg(data_path)
    other = dataclasses.replace(other, head=dataclasses.replace(other.head, expectile=0.9))
    with pytest.raises(pipeline.CheckpointError, match="another config.*head"):
        pipeline.train(other, out, resume=True, log=lambda s: None)


def test_corrupt_checkpoints_are_a_clear_error(run_a, data_path, tmp_path):
    """Both kept checkpoints unreadable (one alone is fallen back from: test_reliability)."""
    run_dir, _ = run_a
    out = tmp_path / "e"
    shutil.copytree(run_dir, out)
    for step in ("40", "60"):
        for f in (out / "checkpoints" / "raw" / step).rglob("*"):
            if f.is_file():
                f.write_bytes(b"garbage")
    with pytest.raises(pipeline.CheckpointError, match="checkpoints/raw: no intact raw checkpoint"):
        pipeline.train(_cfg(data_path), out, resume=True, log=lambda s: None)


def test_nothing_to_resume_and_existing_run_errors(run_a, data_path, tmp_path):
    run_dir, _ = run_a
    with pytest.raises(pipeline.CheckpointError, match="nothing to resume"):
        pipeline.train(_cfg(data_path), tmp_path / "empty", resume=True, log=lambda s: None)
    with pytest.raises(pipeline.CheckpointError, match="already holds a run"):
        pipeline.train(_cfg(data_path), run_dir, log=lambda s: None)


def test_dataset_that_does_not_match_the_env_is_refused(data_path, tmp_path):
    with pytest.raises(formats.DatasetError, match="observations"):
        pipeline.train(_cfg(data_path, env="walker2d"), tmp_path / "f", log=lambda s: None)
    assert not (tmp_path / "f").exists()


def test_config_roundtrip_and_chunk_validation(data_path):
    cfg = _cfg(data_path)
    assert config.TrainConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="multiple of the chunk"):
        dataclasses.replace(cfg, chunk=7)
    with pytest.raises(ValueError, match="unknown preset"):
        config.preset("huge")


def test_metrics_log_cut_by_a_kill_is_tolerated_but_corruption_is_not(tmp_path):
    log = tmp_path / "metrics.jsonl"
    log.write_text('{"phase": "vq", "chunk": 0}\n{"phase": "vq", "chu')
    assert run_log.read(log) == [{"phase": "vq", "chunk": 0}]
    log.write_text('{"phase": "vq", "chu\n{"phase": "vq", "chunk": 1}\n')
    with pytest.raises(pipeline.CheckpointError, match="line 1"):
        run_log.read(log)


def _by_phase(rows):
    """Log rows in phase order (processes that train phases apart interleave their rows)."""
    return sorted(rows, key=lambda r: (pipeline.PHASES.index(r["phase"]), r["chunk"]))


def _assert_same_policies(got_dir, want_dir, methods=None):
    """The run directories hold the same methods (those of `want_dir`, or `methods`) with equal
    specs' fills and equal parameters."""
    from order_jax import policy_io

    got, want = policy_io.load_policies(got_dir), policy_io.load_policies(want_dir, methods=methods)
    assert set(got) == set(want)
    for method in want:
        assert got[method][2].get("fill") == want[method][2].get("fill")
        for a, b in zip(jax.tree.leaves(got[method][1]), jax.tree.leaves(want[method][1]), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_phases_trained_by_separate_calls_equal_one_run(run_a, data_path, tmp_path):
    """vq, then proxy alone, then head and raw: the same numbers as one call, and the
    policies and summary.json only once every phase is complete."""
    run_dir, summary = run_a

    out = tmp_path / "p"
    first = pipeline.train(_cfg(data_path), out, log=lambda s: None, phases=("vq",))
    assert first["pending"] == ["head", "raw", "proxy"]
    assert not (out / "summary.json").exists() and not (out / "policies").exists()
    second = pipeline.train(_cfg(data_path), out, resume=True, log=lambda s: None, phases=("proxy",))
    assert second["pending"] == ["head", "raw"] and set(second["wall_seconds"]) == {"proxy", "total"}
    last = pipeline.train(_cfg(data_path), out, resume=True, log=lambda s: None, phases=("raw", "head"))
    assert "pending" not in last and last["final_metrics"] == summary["final_metrics"]
    assert [r["metrics"] for r in _by_phase(_rows(out))] == [r["metrics"] for r in _rows(run_dir)]
    assert json.loads((out / "summary.json").read_text())["final_metrics"] == summary["final_metrics"]
    assert last["chunk_seconds"] == {p: pytest.approx(sum(r["seconds"] for r in _rows(out) if r["phase"] == p))
                                     for p in pipeline.PHASES}
    _assert_same_policies(out, run_dir)


@pytest.mark.slow
def test_call_that_ends_last_writes_the_results_though_it_started_first(run_a, data_path, tmp_path):
    """Proxy starts while head and raw are untrained; they finish (another call) before the proxy
    does, so the proxy's call, which found them pending at its start, writes summary and policies."""
    run_dir, summary = run_a

    out = tmp_path / "overlap"
    pipeline.train(_cfg(data_path), out, log=lambda s: None, phases=("vq",))
    beside = []

    def log(line):  # the other process's whole call runs while this one is in its first chunk
        if line.startswith("[proxy] step") and not beside:
            beside.append(pipeline.train(_cfg(data_path), out, resume=True, log=lambda s: None,
                                         phases=("head", "raw")))

    last = pipeline.train(_cfg(data_path), out, resume=True, log=log, phases=("proxy",))
    assert beside[0]["pending"] == ["proxy"]
    assert "pending" not in last and last["final_metrics"] == summary["final_metrics"]
    assert json.loads((out / "summary.json").read_text())["final_metrics"] == summary["final_metrics"]
    _assert_same_policies(out, run_dir)


def test_raw_phase_alone_writes_the_raw_state_baselines(run_a, data_path, tmp_path):
    """A call that completes only the raw phase writes iql_* (as one call does), not ORDER's."""
    run_dir, _ = run_a
    from order_jax import policy_io

    out = tmp_path / "raw-only"
    got = pipeline.train(_cfg(data_path), out, log=lambda s: None, phases=("raw",))
    assert got["pending"] == ["vq", "head", "proxy"] and not (out / "summary.json").exists()
    assert got["policies"] == ["iql_fz", "iql_fa", "iql_oracle"]
    for seed_dir in [out, *policy_io.seed_run_dirs(out, (0, 1)).values()]:
        assert policy_io.list_methods(seed_dir) == ["iql_fa", "iql_fz", "iql_oracle"]
    _assert_same_policies(out, run_dir, methods=got["policies"])


def test_phases_whose_inputs_are_missing_or_busy_are_refused(data_path, tmp_path):
    with pytest.raises(pipeline.CheckpointError, match="head phase needs the vq phase"):
        pipeline.train(_cfg(data_path), tmp_path / "q", log=lambda s: None, phases=("head",))
    assert not (tmp_path / "q").exists()
    pipeline.train(_cfg(data_path), tmp_path / "q", log=lambda s: None, phases=("raw",))
    with pytest.raises(pipeline.CheckpointError, match="proxy phase needs the vq phase"):
        pipeline.train(_cfg(data_path), tmp_path / "q", resume=True, log=lambda s: None, phases=("proxy",))
    assert not (tmp_path / "q" / "checkpoints" / "proxy").exists()
    # flock locks belong to an open file, so this process's own lock counts as another's.
    with run_log.phase_lock(tmp_path / "r", "vq"):
        with pytest.raises(run_log.PhaseBusy, match="another process is training the vq phase"):
            pipeline.train(_cfg(data_path), tmp_path / "r", log=lambda s: None, phases=("vq",))
    for bad, skip in [(("vq", "policy"), ()), (("raw",), ("raw",)), ((), ()), (("vq", "vq"), ())]:
        with pytest.raises(ValueError, match="expected distinct phases"):
            pipeline.phases_to_train(skip, bad)


def test_log_rewrite_keeps_rows_another_process_appended(tmp_path):
    """A truncation reads the file at that moment, not this process's copy from its start."""
    path = tmp_path / "metrics.jsonl"
    mine, theirs = run_log.Log(path), run_log.Log(path)
    for c in range(3):
        mine.append({"phase": "head", "chunk": c})
    before = mine.rows()
    theirs.append({"phase": "proxy", "chunk": 0})
    mine.keep_chunks_before("head", 1)
    assert len(before) == 3
    assert mine.rows() == [{"phase": "head", "chunk": 0}, {"phase": "proxy", "chunk": 0}]


def _train_script():
    from script_modules import load_script

    return load_script("train.py")


@pytest.mark.slow  # compiles the tiny preset for one seed (the rest of the file trains two)
def test_train_cli_phases_prints_the_resume_command_that_completes_the_run(data_path, tmp_path, capsys):
    train_script, out = _train_script(), tmp_path / "cli"
    # non-default config fields (the raw-state IQL's input, the IQL budget) must be in the
    # printed command: a resume without them is refused
    base = ["--preset", "tiny", "--dataset", str(data_path), "--seeds", "0", "--raw-input", "standardized",
            "--iql-updates", "60"]
    assert train_script.main([*base, "--phases", "vq", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "phases still to train: head, raw, proxy" in printed and "eval.py" not in printed
    command = printed.split("next: python train.py ")[1].split("\n")[0].split()
    assert train_script.main(command) == 0
    assert f"next: python eval.py {out}" in capsys.readouterr().out
    assert (out / "summary.json").exists()
    saved = json.loads((out / "config.json").read_text())
    assert saved["head"]["steps"] == saved["raw"]["steps"] == 60
    assert train_script.main([*base, "--phases", "vq,critic", "--out", str(tmp_path / "bad")]) == 2
    assert "--phases: expected distinct phases" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_train_cli_refuses_an_iql_budget_off_the_chunk(data_path, tmp_path, capsys):
    """--iql-updates must be whole chunks (tiny: 20 updates): one line, exit 2, no run directory."""
    out = tmp_path / "run"
    assert _train_script().main(["--preset", "tiny", "--dataset", str(data_path), "--iql-updates", "30",
                                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "train.py: error: --iql-updates: expected a positive multiple of 20 (the tiny preset's chunk), got 30"
    assert not out.exists()


@pytest.mark.slow
def test_vq_phase_does_not_read_what_the_head_and_proxy_take_from_it(data_path, tmp_path):
    """head_input and standardize_codes change how Φ is read, not how it is trained: the VQ
    phase's numbers are identical, so such runs may share one trained Φ."""
    cfg = _cfg(data_path)
    other = dataclasses.replace(cfg, vq=dataclasses.replace(cfg.vq, head_input="decoded"),
                                proxy=dataclasses.replace(cfg.proxy, standardize_codes=True))
    for c, name in ((cfg, "codes"), (other, "decoded")):
        pipeline.train(c, tmp_path / name, log=lambda s: None, phases=("vq",))
    a, b = _rows(tmp_path / "codes"), _rows(tmp_path / "decoded")
    assert len(a) == 3 and [r["metrics"] for r in a] == [r["metrics"] for r in b]
