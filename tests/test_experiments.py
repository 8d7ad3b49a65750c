"""Experiments (order_jax.experiments): every extra method trains at tiny scale on a tiny
synthetic dataset, is saved per training seed, loads back through policy_io and runs through
evaluate.evaluate (on a pure-JAX toy env with hopper's sizes: an MJX compile would cost
30–60 s); the reproduce outputs are written from those sweeps; bad CLI arguments and bad
configs give errors naming the flag or field."""

import json
import sys
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import atomic, config, evaluate, iql, masks, pipeline, policy_io, revision
from order_jax.experiments import phases, reproduce

sys.path.insert(0, str(Path(__file__).parent))
from order_jax.data.synthetic import write_synthetic  # noqa: E402

M, A = 11, 3
SEEDS = (0, 1)


class ToyState(NamedTuple):
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    t: jax.Array


class ToyEnv:
    """obs drifts with the action; reward = −|action|², so a policy's actions reach the return."""

    action_size = A

    def reset(self, key):
        return ToyState(jax.random.normal(key, (M,)), jnp.float32(0), jnp.float32(0), jnp.int32(0))

    def step(self, s, action):
        obs = 0.9 * s.obs + 0.1 * jnp.pad(action, (0, M - A))
        return ToyState(obs, -jnp.sum(action ** 2), jnp.float32(0), s.t + 1)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("exp")
    data = root / "synthetic.hdf5"
    write_synthetic(data, n=960)
    cfg = config.preset("tiny", dataset=str(data), seeds=SEEDS)
    run_dir = root / "run"
    # raw_proxy reads the pipeline's raw IQL actor (saved as iql_fz); an untrained one of the
    # tiny config stands in for it here, so the test does not train the whole pipeline.
    for seed, d in policy_io.seed_run_dirs(run_dir, SEEDS).items():
        actor = iql.init(jax.random.PRNGKey(seed), cfg.raw, M, A).actor.params
        policy_io.save_policy(d, "iql_fz", "raw", actor, {
            "env": "hopper", "obs_dim": M, "act_dim": A, "fill": "zero",
            "configs": {"iql": policy_io.config_dict(cfg.raw)}})
    summary = phases.train_extras(cfg, phases.preset("tiny"), run_dir, log=lambda s: None)
    return cfg, run_dir, summary


@pytest.mark.slow
def test_every_method_is_saved_per_seed_and_loads(trained):
    cfg, run_dir, summary = trained
    kinds = {"iql_r": "iql_r", "iql_r_fixed": "iql_r", "continuous": "continuous", "raw_proxy": "raw_proxy"}
    firsts = {}
    for seed, d in policy_io.seed_run_dirs(run_dir, SEEDS).items():
        loaded = policy_io.load_policies(d, list(kinds), env="hopper")
        for m, (_, params, spec) in loaded.items():
            assert spec["kind"] == kinds[m] and spec["train_seed"] == seed
        firsts[seed] = loaded
    # seeds are different runs; RUN_DIR/policies holds the first seed's
    for m in kinds:
        a = jax.tree.leaves(firsts[0][m][1])
        b = jax.tree.leaves(firsts[1][m][1])
        assert any(not np.array_equal(x, y) for x, y in zip(a, b)), m
        top = json.loads((run_dir / "policies" / m / "spec.json").read_text())
        assert top["params_sha256"] == firsts[0][m][2]["params_sha256"]
    # every phase logged finite metrics for both seeds
    rows = [json.loads(x) for x in (run_dir / "experiments.jsonl").read_text().splitlines()]
    assert {r["phase"] for r in rows} == set(phases.PHASES)
    for r in rows:
        for v in r["metrics"].values():
            assert len(v) == 2 and np.all(np.isfinite(v))


@pytest.mark.slow
def test_fixed_variant_records_its_observation_function(trained):
    _, run_dir, _ = trained
    spec = json.loads((run_dir / "seed-0" / "policies" / "iql_r_fixed" / "spec.json").read_text())
    want = list(phases.fixed_mask(M, 0.5, 0))
    assert spec["fixed_mask"] == want == spec["configs"]["iql_r"]["fixed_mask"]
    assert sum(want) == M - 6                     # round(0.5 · 11) factors hidden
    free = json.loads((run_dir / "seed-0" / "policies" / "iql_r" / "spec.json").read_text())
    assert free["configs"]["iql_r"]["fixed_mask"] is None and "fixed_mask" not in free


def test_fixed_mask_properties():
    for ratio in (0.0, 0.3, 0.5, 0.99):
        m = np.array(phases.fixed_mask(M, ratio, 3))
        assert set(np.unique(m)) <= {0.0, 1.0} and m.sum() >= 1
        assert m.sum() == M - min(round(ratio * M), M - 1)
    assert phases.fixed_mask(M, 0.5, 1) == phases.fixed_mask(M, 0.5, 1)
    assert phases.fixed_mask(M, 0.5, 1) != phases.fixed_mask(M, 0.5, 2)


@pytest.mark.slow
def test_policies_run_through_the_sweep_and_reproduce_writes_figures(trained, tmp_path):
    cfg, run_dir, _ = trained
    kw = dict(scenarios=("dynamic", "reduction"), ratios=(0.0, 0.5), episodes=2, episode_length=6,
              block_rows=8)
    curves = reproduce.evaluate_run(run_dir, SEEDS, "hopper", reproduce.EXTRA_METHODS, kw,
                                    env=ToyEnv(), log=None)
    for m, c in curves.items():
        mean = np.asarray(c["score_mean"])
        assert mean.shape == (2, 2) and np.all(np.isfinite(mean)), m
        assert c["se_over"] == "training seeds" and set(c["per_seed_mean"]) == {"0", "1"}
        per = np.asarray(list(c["per_seed_mean"].values()))
        np.testing.assert_allclose(mean, per.mean(0), rtol=1e-9)
        np.testing.assert_allclose(c["score_se"], per.std(0, ddof=1) / np.sqrt(2), rtol=1e-9)
        # returns are −Σ|a|²: a policy that acts (it does: random init) scores below zero-action
        zero = np.asarray(evaluate.evaluate("hopper", _zero_policy(), None, evaluate.SweepConfig(seeds=(0,), **kw),
                                            env=ToyEnv(), log=None).score_mean)
        assert np.all(mean < zero), m
    # The fixed observation function, evaluated through the same path, cached on disk.
    mask = phases.fixed_mask(M, 0.5, 0)
    fkw = dict(kw, scenarios=("fixed",), ratios=(0.5,), fixed_mask=mask)
    msgs = []
    fixed = reproduce.evaluate_run(run_dir, SEEDS, "hopper", ("iql_r_fixed",), fkw, env=ToyEnv(),
                                   log=msgs.append, cache_dir=tmp_path / "cache")
    assert np.asarray(fixed["iql_r_fixed"]["score_mean"]).shape == (1, 1)
    assert not any("cached" in m for m in msgs)
    again = reproduce.evaluate_run(run_dir, SEEDS, "hopper", ("iql_r_fixed",), fkw, env=ToyEnv(),
                                   log=msgs.append, cache_dir=tmp_path / "cache")
    assert again == json.loads(json.dumps(fixed)) and any("cached" in m for m in msgs)
    other = reproduce.evaluate_run(run_dir, SEEDS, "hopper", ("iql_r_fixed",), dict(fkw, episodes=3),
                                   env=ToyEnv(), log=None, cache_dir=tmp_path / "cache")
    assert other["iql_r_fixed"]["episodes_per_seed"] == 3        # another sweep: not the cache

    class OtherEnv(ToyEnv):
        pass

    msgs.clear()
    reproduce.evaluate_run(run_dir, SEEDS, "hopper", ("iql_r_fixed",), fkw, env=OtherEnv(),
                           log=msgs.append, cache_dir=tmp_path / "cache")
    assert not any("cached" in m for m in msgs)                  # another env: not the cache
    results = {"env": "hopper", "preset": "tiny", "train_seeds": list(SEEDS),
               "codebook_size_of": {"order": 40, "order_k5": 5}, "wall_seconds": {"total": 1.0},
               "methods": {**curves, "order": curves["continuous"], "order_k5": curves["raw_proxy"]},
               "fixed": {"mask": list(mask), "hidden_factors": ["a"], "episodes_per_seed": 2,
                         "methods": fixed}}
    written = reproduce.write_outputs(results, tmp_path, "hopper")
    names = {p.name for p in written}
    assert names == {"results.json", "results.csv", "results.md", "fig4_5.png", "fig6bc.png", "fig6d.png"}
    assert all(p.stat().st_size > 0 for p in written)
    assert "fixed,0.5" in (tmp_path / "results.csv").read_text()
    md = (tmp_path / "results.md").read_text()
    assert "## fixed observation function" in md and "| iql_r_fixed |" in md and "| 5 |" in md
    ks, ms, _ = reproduce.k_curve(results)["dynamic"]
    assert ks == [5, 40]
    assert ms[0] == pytest.approx(np.mean(curves["raw_proxy"]["score_mean"][0]))


def _zero_policy():
    from order_jax import policies

    return policies.Policy(lambda p, b: (), lambda p, c, o, m, a, k: (jnp.zeros((o.shape[0], A)), c))


def test_raw_proxy_without_the_pipeline_actor_is_a_clear_error(tmp_path):
    cfg = config.preset("tiny", seeds=(0,))
    with pytest.raises(policy_io.PolicyFileError, match="raw IQL actor.*pipeline.train"):
        phases.train_extras(cfg, phases.preset("tiny"), tmp_path, methods=("raw_proxy",), log=lambda s: None)


def test_experiment_config_errors_name_the_field():
    with pytest.raises(ValueError, match="unknown experiment preset 'huge'"):
        phases.preset("huge")
    with pytest.raises(ValueError, match="fixed_ratio"):
        phases.preset("tiny", fixed_ratio=1.0)
    with pytest.raises(ValueError, match="vae steps .* multiple of the chunk"):
        phases.preset("tiny", chunk=30)
    with pytest.raises(ValueError, match="unknown method"):
        phases.train_extras(config.preset("tiny"), phases.preset("tiny"), "/nonexistent", methods=("sac",))


@pytest.mark.parametrize("argv, flag", [
    (["--env", "ant"], "--env: unknown environment 'ant'"),
    (["--preset", "huge"], "--preset: unknown preset 'huge'"),
    (["--env", "walker2d"], "--dataset: the embedded dataset is hopper-medium"),
    (["--dataset", "/no/such.hdf5"], "--dataset: /no/such.hdf5 is not a file"),
    (["--seeds", "0,0"], "--seeds: expected distinct"),
    (["--seeds", "a"], "--seeds: expected a comma list of int"),
    (["--codebook-sizes", "1,5"], "--codebook-sizes: expected distinct sizes >= 2"),
    (["--episodes", "0"], "--episodes: must be >= 1"),
    (["--ratios", "0.5,1.5"], "--ratios: expected missing ratios in [0, 1]"),
    (["--max-steps", "0"], "--max-steps: must be >= 1"),
    (["--methods", "iql_r,sac"], "--methods: unknown method(s) ['sac']"),
    # the quick preset's chunks: 1000 (pipeline) and 500 (extras)
    (["--iql-updates", "1500"], "--iql-updates: expected a positive multiple of 1000"),
    (["--iql-updates", "0"], "--iql-updates: expected a positive multiple of 1000"),
    (["--preset", "paper", "--iql-updates", "2000"], "--iql-updates: expected a positive multiple of 5000"),
])
def test_reproduce_cli_errors_name_the_flag(argv, flag, capsys):
    with pytest.raises(SystemExit) as e:
        reproduce.main(argv)
    assert e.value.code == 2
    assert flag in capsys.readouterr().err


@pytest.mark.slow
def test_alignment_measures_on_masked_factors(trained, tmp_path):
    from order_jax.experiments import alignment

    cfg, run_dir, _ = trained
    atomic.write_json(run_dir / "config.json", cfg.to_dict())   # what pipeline.train writes
    res = alignment.alignment(run_dir, ratios=(0.1, 0.9), windows=4, window=8)
    assert set(res) == {"continuous", "raw"}          # no ORDER policy in this run dir
    for v, r in res.items():
        assert r["ratios"] == [0.1, 0.9] and len(r["measure"]) == 2
        assert all(np.isfinite(m) and m >= 0 for m in r["measure"]), (v, r)
        per = np.array(list(r["per_seed"].values()))                   # one row per training seed
        assert per.shape == (len(SEEDS), 2)
        np.testing.assert_allclose(r["measure"], per.mean(0))
        np.testing.assert_allclose(r["measure_se"], per.std(0, ddof=1) / np.sqrt(len(SEEDS)))
        np.testing.assert_allclose(r["nmse"], r["measure"])              # continuous / raw: same
        nmse = np.array([r["nmse_per_seed"][s] for s in r["per_seed"]])   # what claims reads
        np.testing.assert_allclose(r["nmse"], nmse.mean(0))
        np.testing.assert_allclose(r["nmse_se"], nmse.std(0, ddof=1) / np.sqrt(len(SEEDS)))
    assert not np.allclose(*res["raw"]["per_seed"].values())            # seeds really differ
    # the command's file: the same variants, with what made them
    argv = [str(run_dir), "--ratios", "0.1,0.9", "--windows", "4", "--window", "8", "--out", str(tmp_path)]
    assert alignment.main(argv) == 0
    doc = json.loads((tmp_path / "alignment.json").read_text())
    assert doc["command"] == "python -m order_jax.experiments.alignment " + " ".join(argv)
    assert (doc["scenario"], doc["windows"], doc["window"]) == ("dynamic", 4, 8)
    np.testing.assert_allclose(doc["variants"]["raw"]["nmse_per_seed"]["0"], res["raw"]["nmse_per_seed"]["0"])
    with pytest.raises(FileNotFoundError, match="config.json"):
        alignment.alignment(run_dir / "seed-0", ratios=(0.5,))


def test_a_killed_phase_resumes_from_its_checkpoint_and_repeats_the_uninterrupted_numbers(tmp_path):
    """_run_phase with checkpoints: a run killed after chunk 3 of 5 (checkpoint every 2) and
    resumed ends in the uninterrupted run's state and logs each chunk once. The toy chunk adds
    a key-dependent draw, so a chunk re-run with the wrong key would change the state."""
    def chunk_fn(state, data, keys):
        draw = jax.vmap(lambda k: jax.random.uniform(k))(keys)                  # [S]
        return {"x": state["x"] * 2.0 + draw}, {"toy/m": jnp.stack([draw, draw], 1)}

    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(2))
    init = {"x": jnp.zeros(2)}
    ident = {"config": "toy", "seeds": [0, 1]}
    run = lambda d, fn, ck: phases._run_phase("toy", fn, init, None, keys, 50, 10, d / "experiments.jsonl",  # noqa: E731
                                              lambda *_: None, 2, ident, ck)
    (tmp_path / "a").mkdir(), (tmp_path / "b").mkdir()
    full = run(tmp_path / "a", chunk_fn, 2)

    calls = []

    def killed(state, data, ks):
        if len(calls) == 3:
            raise KeyboardInterrupt          # the kill, during chunk 3
        calls.append(1)
        return chunk_fn(state, data, ks)

    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "b", killed, 2)
    assert json.loads((tmp_path / "b" / "checkpoints" / "extras-toy.json").read_text())["ident"] == ident
    assert len(calls) == 3                   # chunks 0-2 ran; the checkpoint holds chunks 0-1
    resumed = run(tmp_path / "b", chunk_fn, 2)
    np.testing.assert_array_equal(np.asarray(resumed["x"]), np.asarray(full["x"]))
    rows = [json.loads(x) for x in (tmp_path / "b" / "experiments.jsonl").read_text().splitlines()]
    assert [r["chunk"] for r in rows] == [0, 1, 2, 3, 4]
    # another config's checkpoint is not resumed from: all 5 chunks run again
    runs = []

    def counted(state, data, ks):
        runs.append(1)
        return chunk_fn(state, data, ks)

    phases._run_phase("toy", counted, init, None, keys, 50, 10, tmp_path / "b" / "experiments.jsonl",
                      lambda *_: None, 2, {"config": "other", "seeds": [0, 1]}, 2)
    assert len(runs) == 5


def test_an_extra_phase_falls_back_from_a_corrupt_newest_checkpoint_as_the_pipeline_does(tmp_path):
    """The extra methods' phases use the pipeline's orbax store: killed in chunk 4 of 5 (saves
    after chunks 1 and 3, steps 20 and 40), the newest checkpoint garbled, the resumed phase
    moves it aside, resumes at step 20 and still ends in the uninterrupted state, which the toy
    chunk's closed form gives: x_c = 2 x_{c-1} + u_c, u_c = uniform(fold_in(key, c))."""
    def chunk_fn(state, data, keys):
        draw = jax.vmap(lambda k: jax.random.uniform(k))(keys)
        return {"x": state["x"] * 2.0 + draw}, {"toy/m": jnp.stack([draw, draw], 1)}

    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(2))
    want = np.zeros(2)
    for c in range(5):
        want = 2.0 * want + np.array([float(jax.random.uniform(jax.random.fold_in(k, c))) for k in keys])
    calls = []

    def killed(state, data, ks):
        if len(calls) == 4:
            raise KeyboardInterrupt
        calls.append(1)
        return chunk_fn(state, data, ks)

    log_path, lines = tmp_path / "experiments.jsonl", []
    run = lambda fn: phases._run_phase("toy", fn, {"x": jnp.zeros(2)}, None, keys, 50, 10, log_path,  # noqa: E731
                                       lines.append, 2, {"config": "toy"}, 2)
    with pytest.raises(KeyboardInterrupt):
        run(killed)
    folder = tmp_path / "checkpoints" / "extras-toy"
    assert sorted(p.name for p in folder.iterdir() if p.name.isdigit()) == ["20", "40"]
    for f in (folder / "40").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    resumed = run(chunk_fn)
    text = "\n".join(lines)
    assert "falling back to the intact checkpoint at step 20" in text and "resumed at step 20" in text
    assert (tmp_path / "checkpoints" / "extras-toy.corrupt" / "40").is_dir()
    np.testing.assert_allclose(np.asarray(resumed["x"]), want, rtol=1e-6)


@pytest.mark.slow
def test_generated_trajectories_record_the_full_state_the_masked_policy_drives():
    """alignment.generate against a numpy loop of ToyEnv: the policy acts on the masked state
    (masked slots 0) and the record holds the full state, the previous action and validity;
    after the terminal step a row is no longer valid."""
    from order_jax.policies import Policy
    from order_jax.experiments import alignment

    W = np.linspace(-0.5, 0.5, M * A).reshape(M, A)
    pol = Policy(lambda p, b: jnp.zeros((b,)),
                 lambda p, c, obs, mask, prev, key: (jnp.tanh(obs @ p), c))

    class Stops(ToyEnv):
        def step(self, s, action):
            n = super().step(s, action)
            return n._replace(done=(n.t >= 4).astype(jnp.float32))

    B, T = 3, 6
    mask = np.asarray(masks.sample_masks(jax.random.PRNGKey(1), "reduction", 0.5, B, T, M))
    key = jax.random.PRNGKey(2)
    for env, last_valid in ((ToyEnv(), T), (Stops(), 4)):
        tr = jax.jit(lambda p, m, k: alignment.generate(env, pol, p, m, k))(jnp.asarray(W), mask, key)
        obs0 = np.asarray(jax.vmap(env.reset)(jax.random.split(jax.random.split(key)[0], B)).obs)
        o, prev = obs0.copy(), np.zeros((B, A))
        for t in range(min(T, last_valid)):
            np.testing.assert_allclose(np.asarray(tr.observations[:, t]), o, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(np.asarray(tr.prev_actions[:, t]), prev, rtol=1e-5, atol=1e-6)
            a = np.tanh(np.where(mask[:, t] > 0, o, 0.0) @ W)
            o, prev = 0.9 * o + 0.1 * np.pad(a, ((0, 0), (0, M - A))), a
        np.testing.assert_array_equal(np.asarray(tr.valid), np.broadcast_to(np.arange(T) < last_valid, (B, T)))
        np.testing.assert_array_equal(np.asarray(tr.starts)[:, 0], 1.0)
        assert float(np.asarray(tr.starts)[:, 1:].sum()) == 0.0


@pytest.mark.parametrize("name", ["quick", "paper"])
def test_iql_r_gets_the_decision_heads_update_budget(name):
    """Equal budget: IQL_R's updates = ORDER's head's at every preset; at the quick preset also
    the head's transitions per update (windows × steps = the head's IQL batch) and the proxy
    GRU's width; both IQL_R variants differ only in reading r_{t-1}."""
    head, exp = config.preset(name).head, phases.preset(name)
    assert exp.iql_r.steps == head.steps == exp.cont_head.steps
    if name == "quick":
        assert exp.iql_r.batch_size * exp.iql_r.window == head.batch_size
        assert exp.iql_r.gru_hidden == config.preset(name).proxy.hidden
    assert exp.phase_steps()["iql_r_norew"] == exp.iql_r.steps


def test_iql_updates_gives_every_iql_of_the_comparison_one_budget():
    """--iql-updates N: the decision head, the raw-state IQL, IQL_R (all three variants read
    iql_r) and the continuous head at N updates, each actor's cosine schedule N long; the encoder
    and proxy phases keep the preset's lengths (quick: VQ 3000, proxy 4000, VAE 3000)."""
    import optax

    cfg, exp = reproduce.with_iql_updates(config.preset("quick"), phases.preset("quick"), 100_000)
    assert (cfg.head.steps, cfg.raw.steps, exp.iql_r.steps, exp.cont_head.steps) == (100_000,) * 4
    assert set(exp.phase_steps()[m] for m in ("iql_r", "iql_r_norew", "iql_r_fixed")) == {100_000}
    assert (cfg.vq.steps, cfg.proxy.steps, exp.vae.steps, exp.cont_proxy.steps) == (3000, 4000, 3000, 4000)
    assert reproduce.iql_updates_of(cfg, exp) == 100_000
    # the actor's cosine schedule spans N: half its learning rate at N / 2
    lr = optax.cosine_decay_schedule(cfg.head.actor_lr, cfg.head.steps)
    assert float(lr(50_000)) == pytest.approx(cfg.head.actor_lr / 2, rel=1e-6)
    # a file from before the field: its preset's budget (quick: 20k for every IQL)
    assert reproduce.recorded_iql_updates({"preset": "quick"}) == 20_000
    assert reproduce.recorded_iql_updates({"preset": "quick", "iql_updates": 60}) == 60
    # tiny's IQL_R trains 20 updates beside its 40-update head: reported per phase
    assert reproduce.iql_updates_of(config.preset("tiny"), phases.preset("tiny")) == {
        "head": 40, "raw": 40, "iql_r": 20, "cont_head": 40}


def test_the_recorded_command_keeps_empty_and_spaced_arguments():
    assert revision.command_line("python -m order_jax.experiments.reproduce",
                                 ["--methods", "", "--codebook-sizes", "", "--out", "a b"]) == (
        "python -m order_jax.experiments.reproduce --methods '' --codebook-sizes '' --out 'a b'")


def test_training_seconds_count_every_call_that_trained_a_run(tmp_path):
    """A run trained over several calls reports its chunks' seconds over all of them: the
    extras' from their log (each method's phases only, a torn last line dropped), a finished
    pipeline's from its summary (None for a summary from before the field), hand-summed."""
    log = tmp_path / "experiments.jsonl"
    rows = [("iql_r", 0, 1.5), ("iql_r", 1, 2.0), ("vae", 0, 3.0), ("cont_head", 0, 4.0),
            ("cont_proxy", 0, 0.5), ("raw_proxy", 0, 7.0)]
    log.write_text("".join(json.dumps({"phase": ph, "chunk": c, "seconds": t}) + "\n" for ph, c, t in rows)
                   + '{"phase": "iql_r", "chunk": 2, "seco')
    assert phases.chunk_seconds(tmp_path, ("iql_r",)) == pytest.approx(3.5)
    assert phases.chunk_seconds(tmp_path, ("continuous",)) == pytest.approx(7.5)
    assert phases.chunk_seconds(tmp_path, ("iql_r", "continuous", "iql_r_fixed")) == pytest.approx(11.0)
    assert phases.chunk_seconds(tmp_path / "none", ("iql_r",)) is None
    run_dir = tmp_path / "main"
    run_dir.mkdir()
    summary = {"wall_seconds": {"proxy": 40.0, "total": 41.0},
               "chunk_seconds": {"vq": 10.0, "head": 200.25, "raw": 190.5, "proxy": 39.5}}
    (run_dir / "summary.json").write_text(json.dumps(summary))
    assert reproduce._train_order(None, run_dir, log=lambda m: None) == (41.0, pytest.approx(440.25))
    del summary["chunk_seconds"]
    (run_dir / "summary.json").write_text(json.dumps(summary))
    assert reproduce._train_order(None, run_dir, log=lambda m: None) == (41.0, None)
    # results.md shows both columns, and a file from before the field still renders
    curve = {"se_over": "1 training seed", "episodes_per_seed": 1, "scenarios": ["dynamic"],
             "ratios": [0.0], "score_mean": [[1.0]], "score_se": [[0.0]]}
    base = {"env": "hopper", "preset": "tiny", "train_seeds": [0], "methods": {"order": curve},
            "codebook_size_of": {}}
    md = reproduce.markdown({**base, "wall_seconds": {"train_order_main": 41.0, "evaluate": 3.0},
                             "train_chunk_seconds": {"train_order_main": 440.25}})
    assert "| train_order_main | 41 | 440 |" in md and "| evaluate | 3 |  |" in md
    md = reproduce.markdown({**base, "wall_seconds": {"train_order_main": 41.0}})
    assert "| train_order_main | 41 |  |" in md


@pytest.mark.slow
def test_reproduce_run_end_to_end_at_a_toy_size(tmp_path):
    """reproduce.run trains the pipeline, one extra method and one more codebook size at the
    tiny preset (every IQL at --iql-updates 60), evaluates them on the toy env and writes its
    outputs; each curve in results.json equals a separate evaluate.evaluate of that seed's saved
    policy, and results.csv holds the same numbers."""
    data = tmp_path / "synthetic.hdf5"
    write_synthetic(data, n=960)
    out = tmp_path / "repro"
    argv = ["--preset", "tiny", "--dataset", str(data), "--seeds", "0,1", "--methods", "iql_r",
            "--codebook-sizes", "5", "--episodes", "2", "--ratios", "0,0.5", "--max-steps", "6",
            "--block-rows", "8", "--iql-updates", "60", "--out", str(out)]
    p = reproduce.build_parser()
    a = p.parse_args(argv)
    reproduce.check_args(p, a)
    a.argv = argv
    results = reproduce.run(a, env=ToyEnv(), log=lambda m: None)
    written = json.loads((out / "results.json").read_text())
    assert written == json.loads(json.dumps(results))
    # provenance: the checkout's commit (as git itself reports it) and the data the run recorded
    import subprocess

    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(reproduce.__file__).parent,
                          capture_output=True, text=True).stdout.strip()
    assert (written["git_revision"] or "").split("+")[0] == head     # None outside a git checkout
    assert written["dataset_fingerprint"] == json.loads((out / "main" / "config.json").read_text())["dataset_fingerprint"]
    assert written["dataset_fingerprint"]["transitions"] == 960
    # the budget the runs trained with, as their own records say
    assert written["iql_updates"] == 60
    run_cfg = json.loads((out / "main" / "config.json").read_text())
    assert run_cfg["head"]["steps"] == run_cfg["raw"]["steps"] == 60
    assert json.loads((out / "main" / "experiments_config.json").read_text())["iql_r"]["steps"] == 60
    assert "every IQL at 60 updates" in (out / "results.md").read_text().splitlines()[0]
    # training seconds: each run's logged chunks (one call trained all of them here)
    logged = {name: sum(json.loads(x)["seconds"] for x in (out / d / f).read_text().splitlines() if x.strip())
              for name, d, f in (("train_order_main", "main", "metrics.jsonl"),
                                 ("train_extras", "main", "experiments.jsonl"),
                                 ("train_order_k5", "k5", "metrics.jsonl"))}
    assert written["train_chunk_seconds"] == pytest.approx(logged, abs=0.01)
    for name in ("results.csv", "results.md", "fig4_5.png", "fig6d.png"):
        assert (out / name).stat().st_size > 0, name
    assert set(written["methods"]) >= {"order", "oracle", "iql_fz", "iql_fa", "iql_r", "order_k5"}
    kw = dict(ratios=(0.0, 0.5), episodes=2, episode_length=6, block_rows=8,
              queue_rows=max(evaluate.QUEUE_ROWS, 8))
    import csv

    rows = {(r["method"], r["scenario"], float(r["eta"])): r
            for r in csv.DictReader((out / "results.csv").read_text().splitlines())}
    for method, folder in (("order", "main"), ("iql_r", "main"), ("order", "k5")):
        key = method if folder == "main" else "order_k5"
        for seed, d in policy_io.seed_run_dirs(out / folder, (0, 1)).items():
            pol, params, spec = policy_io.load_policy(d, method, env="hopper")
            res = evaluate.evaluate("hopper", pol, params, evaluate.SweepConfig(seeds=(seed,), **kw),
                                    env=ToyEnv(), full_state=policy_io.full_state(spec), log=None)
            np.testing.assert_allclose(written["methods"][key]["per_seed_mean"][str(seed)],
                                       res.score_mean, rtol=1e-9)
        c = written["methods"][key]
        for i, scen in enumerate(c["scenarios"]):
            for j, eta in enumerate(c["ratios"]):
                assert float(rows[(key, scen, eta)]["score_mean"]) == pytest.approx(
                    c["score_mean"][i][j], abs=1e-4)


def test_a_config_written_before_a_field_existed_is_the_same_config(tmp_path):
    cfg = phases.preset("quick", env="hopper")
    old = cfg.to_dict()
    for part in ("cont_proxy", "raw_proxy"):          # as written before corruption_gate existed
        del old[part]["corruption_gate"]
    assert old != cfg.to_dict()
    assert phases.ExperimentConfig.complete(old) == cfg.to_dict()
    old_ident = cfg.identity()
    del old_ident["cont_proxy"]["corruption_gate"]
    assert phases.ExperimentConfig.complete(old_ident) == cfg.identity()
    # a value that differs stays different
    assert phases.ExperimentConfig.complete(dict(old, fixed_seed=7)) != cfg.to_dict()
    # an earlier train_extras call's summary is found through such a file
    (tmp_path / "experiments_config.json").write_text(json.dumps(old))
    (tmp_path / "experiments_summary.json").write_text(json.dumps({"methods": ["iql_r"]}))
    assert phases._earlier_summary(tmp_path, cfg) == {"methods": ["iql_r"]}
    (tmp_path / "experiments_config.json").write_text(json.dumps(dict(old, fixed_seed=7)))
    assert phases._earlier_summary(tmp_path, cfg) == {}
