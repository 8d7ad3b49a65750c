"""Evaluation between training chunks (order_jax.chunk_eval through pipeline.train), on the
tiny synthetic dataset and a pure-JAX toy env whose return depends on every action."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from order_jax import evaluate, pipeline, policy_io
from order_jax.chunk_eval import ChunkEvalConfig

sys.path.insert(0, str(Path(__file__).parent))
from test_experiments import ToyEnv  # noqa: E402
from test_pipeline import _cfg, _rows, _train_script, data_path  # noqa: E402,F401  (data_path: the fixture)

CE = ChunkEvalConfig(every=2, episodes=4, scenario="dynamic", eta=0.5, episode_length=12, seed=3)


def _eval_rows(run_dir):
    rows = [json.loads(line) for line in (run_dir / "eval.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]


def _metrics(run_dir):
    return [(r["phase"], r["chunk"], r["metrics"]) for r in _rows(run_dir)]


@pytest.fixture(scope="module")
def runs(data_path, tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    cfg = _cfg(data_path)
    with_eval, plain = root / "with", root / "plain"
    summary = pipeline.train(cfg, with_eval, chunk_eval=CE, eval_env=ToyEnv(), log=lambda s: None)
    pipeline.train(cfg, plain, log=lambda s: None)
    return cfg, with_eval, plain, summary


@pytest.mark.slow
def test_rows_per_phase_at_the_due_chunks(runs):
    cfg, run_dir, _, summary = runs
    rows = _eval_rows(run_dir)
    n_chunks = cfg.phase_steps()["head"] // cfg.chunk_of("head")
    due = [c for c in range(n_chunks) if (c + 1) % CE.every == 0 or c + 1 == n_chunks]
    assert due == [1, 2]
    assert [(r["phase"], r["chunk"]) for r in rows] == [(p, c) for p in ("head", "raw", "proxy") for c in due]
    methods = {r["phase"]: (r["method"], r["scenario"], r["eta"]) for r in rows}
    assert methods == {"head": ("oracle", "full", 0.0), "raw": ("iql_oracle", "full", 0.0),
                       "proxy": ("order", "dynamic", 0.5)}
    for r in rows:
        assert len(r["return"]) == len(cfg.seeds) == len(r["score"])
        assert np.all(np.isfinite(r["return"])) and r["nonfinite"] == 0
        assert r["length"] == [CE.episode_length] * len(cfg.seeds)
    # the curve follows training: the head's actions (hence the toy return) moved between chunks
    head = [r["return"] for r in rows if r["phase"] == "head"]
    assert head[0] != head[1]
    assert summary["last_chunk_eval"]["proxy"]["chunk"] == 2


@pytest.mark.slow
def test_evaluation_does_not_change_training(runs):
    _, with_eval, plain, _ = runs
    assert _metrics(with_eval) == _metrics(plain)
    assert not (plain / "eval.jsonl").exists()


@pytest.mark.slow
def test_last_row_of_each_phase_equals_the_evaluator_on_the_saved_policy(runs):
    """Same episodes as `eval.py --seeds 3 --episodes 4` on the saved policies."""
    cfg, run_dir, _, _ = runs
    last = {r["phase"]: r for r in _eval_rows(run_dir)}
    env = ToyEnv()
    for phase, method, scen, eta in (("head", "oracle", "dynamic", 0.0), ("raw", "iql_oracle", "dynamic", 0.0),
                                     ("proxy", "order", CE.scenario, CE.eta)):
        sweep = evaluate.SweepConfig(scenarios=(scen,), ratios=(eta,), seeds=(CE.seed,),
                                     episodes=CE.episodes, episode_length=CE.episode_length)
        for i, d in enumerate(policy_io.seed_run_dirs(run_dir, cfg.seeds).values()):
            policy, params, spec = policy_io.load_policy(d, method, env="hopper")
            res = evaluate.evaluate("hopper", policy, params, sweep, env=env, log=None,
                                    full_state=policy_io.full_state(spec))
            np.testing.assert_allclose(last[phase]["return"][i], res.returns[0, 0, 0].mean(),
                                       rtol=1e-5, err_msg=f"{phase} seed index {i}")


@pytest.mark.slow
def test_killed_and_resumed_run_rewrites_the_same_rows(runs, data_path, tmp_path):
    """Checkpoints only at a phase's end: stopped after proxy chunk 1 (evaluated, not
    checkpointed), the resumed run redoes the proxy phase and must replace its rows."""
    cfg, run_dir, _, _ = runs
    part = tmp_path / "part"
    cfg3 = _cfg(data_path, checkpoint_every=3)     # the numbers do not depend on checkpointing
    pipeline.train(cfg3, part, chunk_eval=CE, eval_env=ToyEnv(), log=lambda s: None,
                   stop_after=("proxy", 1))
    rows_before = _eval_rows(part)
    assert rows_before[-1]["phase"] == "proxy" and rows_before[-1]["chunk"] == 1
    pipeline.train(cfg3, part, resume=True, chunk_eval=CE, eval_env=ToyEnv(), log=lambda s: None)
    assert _eval_rows(part) == _eval_rows(run_dir)
    assert _metrics(part) == _metrics(run_dir)


@pytest.mark.parametrize("kw, field", [
    (dict(every=0), "every"), (dict(episodes=0), "episodes"), (dict(scenario="fixed"), "scenario"),
    (dict(eta=1.5), "eta"), (dict(episode_length=0), "episode_length"), (dict(seed=-1), "seed")])
def test_bad_options_name_the_field(kw, field):
    with pytest.raises(ValueError, match=f"ChunkEvalConfig.{field}"):
        ChunkEvalConfig(**kw)


def _script(name, *args, timeout=600):
    env = dict(os.environ)
    env["XLA_FLAGS"] = os.environ.get("ORDER_JAX_TEST_XLA_FLAGS", "")
    root = Path(__file__).resolve().parents[1]
    return subprocess.run([sys.executable, str(root / name), *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, env=env, cwd=root)


@pytest.mark.slow
def test_train_cli_on_the_embedded_data_then_eval_cli_agree(tmp_path, capsys):
    """`train.py --eval-every` on the real MJX hopper (vmapped over 2 seeds' parameters), then
    eval.py on the run directory (first seed's ORDER policy) with the same episodes. One method:
    each eval.py method kind is another MJX compile, and the other phases' rows are checked
    against the evaluator above (toy env)."""
    run = tmp_path / "run"
    r = _script("train.py", "--preset", "tiny", "--seeds", "0,1", "--eval-every", "2",
                "--eval-episodes", "2", "--eval-max-steps", "20", "--out", run)
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"next: python eval.py {run}" in r.stdout and "[eval] proxy step 40" in r.stdout
    last = {row["phase"]: row for row in _eval_rows(run)}
    assert set(last) == {"head", "raw", "proxy"}
    out = tmp_path / "eval.json"
    # 2 slots per device (not 64): the 2 episodes need no more, and each slot is stepped
    r = _script("eval.py", run, "--seeds", "0", "--episodes", "2", "--max-steps", "20", "--ratios", "0.5",
                "--scenarios", "dynamic", "--methods", "order", "--block-rows", "2", "--out", out, "--quiet")
    assert r.returncode == 0, r.stderr[-3000:]
    methods = json.loads(out.read_text())["methods"]
    np.testing.assert_allclose(last["proxy"]["return"][0], np.mean(methods["order"]["returns"][0][0][0]),
                               rtol=1e-5)
    # bad evaluation options: refused before anything is written (in this process: no launch)
    code = _train_script().main(["--preset", "tiny", "--eval-every", "1", "--eval-eta", "2",
                                 "--out", str(tmp_path / "bad")])
    err = capsys.readouterr().err
    assert code == 2 and "--eval-* options" in err and "eta" in err
    assert not (tmp_path / "bad").exists()
