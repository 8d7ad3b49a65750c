"""Tests for order_jax.data.collect and the embedded hopper-medium dataset.

- the embedded default loads through read_dataset, its behaviour returns (recomputed from
  rewards and episode boundaries) match its metadata, and it is a medium-level dataset;
- episode splitting (complete episodes only) against a hand-made example;
- a tiny random-level collection (one jit of the scanned recorder): shapes, dtypes, terminals
  vs the env's termination rule, timeouts only at the 1000-step limit or a stream end,
  next_observations continuity inside episodes, and its metadata against a numpy loop.
"""

import os

import numpy as np
import pytest

from order_jax.data import collect, recording
from order_jax.data.formats import read_dataset

ASSETS = os.path.join(os.path.dirname(collect.__file__), "..", "assets")
EMBEDDED = os.path.join(ASSETS, "hopper-medium.hdf5")


def _loop_episodes(rewards, terminals, timeouts, limit=1000, complete_only=True):
    """Reference for the metadata: one pass over the rows, an episode closed at each terminal
    or timeout and kept (complete_only) if it terminated or lasted `limit` steps."""
    rets, lens, ret, n = [], [], 0.0, 0
    for r, term, tout in zip(rewards.tolist(), terminals.tolist(), timeouts.tolist()):
        ret, n = ret + r, n + 1
        if term or tout:
            if term or n >= limit or not complete_only:
                rets.append(ret)
                lens.append(n)
            ret, n = 0.0, 0
    return np.array(rets), np.array(lens)


def test_episode_returns_complete_only():
    r = np.arange(10, dtype=np.float32)
    term = np.zeros(10, bool)
    tout = np.zeros(10, bool)
    term[2] = True          # episode 0..2 terminates
    tout[6] = True          # 3..6 reaches the (test) limit of 4 steps
    tout[9] = True          # 7..9 cut after 3 steps by the end of recording: left out
    rets, lens = collect.episode_returns(r, term, tout, episode_length=4)
    np.testing.assert_allclose(rets, [0 + 1 + 2, 3 + 4 + 5 + 6])
    np.testing.assert_array_equal(lens, [3, 4])
    rets_all, lens_all = collect.episode_returns(r, term, tout, 4, complete_only=False)
    np.testing.assert_allclose(rets_all, [3, 18, 24])
    np.testing.assert_array_equal(lens_all, [3, 4, 3])


def test_flatten_streams_marks_stream_ends():
    b, t = 2, 4
    out = {"rewards": np.ones((b, t), np.float32),
           "terminals": np.zeros((b, t), bool), "timeouts": np.zeros((b, t), bool)}
    out["terminals"][1, 3] = True
    flat = recording.flatten_streams(out, 7)
    assert flat["rewards"].shape == (7,)
    # stream 0 ends at flat index 3 (timeout), stream 1 is cut at 6 (timeout)
    np.testing.assert_array_equal(np.flatnonzero(flat["timeouts"]), [3, 6])
    assert not flat["terminals"][:7].any()
    flat8 = recording.flatten_streams(out, 8)
    np.testing.assert_array_equal(np.flatnonzero(flat8["timeouts"]), [3])
    assert flat8["terminals"][7]


def test_choose_checkpoints():
    ck = [{"step": s, "eval_return": r, "path": f"p{s}"}
          for s, r in [(0, 10), (1, 500), (2, 1000), (3, 3000), (4, 2900)]]
    ch = collect.choose_checkpoints(ck, "medium")
    assert ch["best"]["step"] == 3 and ch["medium"]["step"] == 2   # closest to 1000
    assert [c["step"] for c in ch["replay"]] == [0, 1, 2]
    assert collect.choose_checkpoints(ck, "medium", medium_return=450)["medium"]["step"] == 1
    assert collect.choose_checkpoints(ck, "medium", medium_step=4)["medium"]["step"] == 4
    with pytest.raises(ValueError, match="no checkpoint at step"):
        collect.choose_checkpoints(ck, "medium", medium_step=7)


def test_embedded_default_loads_and_matches_metadata():
    arrays, meta = read_dataset(EMBEDDED, env="hopper")
    n = arrays["observations"].shape[0]
    assert 100_000 <= n <= 200_000
    assert os.path.getsize(EMBEDDED) <= 15 * 2**20
    assert arrays["observations"].dtype == np.float32
    assert meta["env"] == "hopper" and meta["level"] == "medium"
    from order_jax.envs import get_spec

    assert meta["physics"] == get_spec("hopper").physics.as_dict()
    rets, lens = _loop_episodes(arrays["rewards"], arrays["terminals"], arrays["timeouts"])
    b = meta["behaviour"]
    assert len(rets) == b["episodes_complete"] > 50
    np.testing.assert_allclose(np.mean(rets), b["mean_return"], rtol=1e-5)
    np.testing.assert_allclose(np.std(rets), b["std_return"], rtol=1e-4)
    # D4RL's hopper references (infos.py): random -20.272305, expert 3234.3
    np.testing.assert_allclose(100 * (np.mean(rets) + 20.272305) / (3234.3 + 20.272305),
                               b["normalized_score"], rtol=1e-5)
    # a medium-level behaviour policy (D4RL hopper-medium: normalised ~44)
    assert 25 <= b["normalized_score"] <= 65
    # inside an episode, next_observations[i] == observations[i + 1]
    cont = ~(arrays["terminals"] | arrays["timeouts"])[:-1]
    np.testing.assert_array_equal(arrays["next_observations"][:-1][cont],
                                  arrays["observations"][1:][cont])
    # timeouts are either at the 1000-step limit or the end of one of the recording streams
    _, lens_all = _loop_episodes(arrays["rewards"], arrays["terminals"], arrays["timeouts"],
                                 complete_only=False)
    assert lens_all.max() <= 1000
    ends = np.flatnonzero(arrays["terminals"] | arrays["timeouts"])
    assert int(np.sum(lens_all < 1000) - np.sum(arrays["terminals"])) <= \
        meta["collection"]["num_envs"]
    assert ends[-1] == n - 1


@pytest.fixture(scope="module")
def tiny_random(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "hopper-random.hdf5"
    meta = collect.collect("hopper", "random", 600, str(out), seed=3, num_envs=4,
                           log=lambda s: None)
    return out, meta


@pytest.mark.slow
def test_tiny_random_collection(tiny_random):
    out, meta = tiny_random
    arrays, m = read_dataset(str(out), env="hopper")
    n = 600
    assert arrays["observations"].shape == (n, 11)
    assert arrays["next_observations"].shape == (n, 11)
    assert arrays["actions"].shape == (n, 3)
    assert arrays["rewards"].shape == arrays["terminals"].shape == arrays["timeouts"].shape \
        == (n,)
    assert arrays["terminals"].dtype == np.bool_ and arrays["observations"].dtype == np.float32
    assert np.all(np.abs(arrays["actions"]) <= 1.0)
    assert not np.any(arrays["terminals"] & arrays["timeouts"])
    # random hopper falls within ~20-60 steps: many terminals, each one a broken health rule
    term = arrays["terminals"]
    assert term.sum() >= 5
    nxt = arrays["next_observations"][term]
    z, angle = nxt[:, 0], nxt[:, 1]
    unhealthy = (z <= 0.7) | (np.abs(angle) >= 0.2) | np.any(np.abs(nxt[:, 1:]) >= 100, axis=1)
    assert unhealthy.all()
    # and no non-terminal step is unhealthy
    ok = arrays["next_observations"][~term]
    assert np.all((ok[:, 0] > 0.7) & (np.abs(ok[:, 1]) < 0.2))
    # timeouts: 150 steps per stream (< 1000): exactly the 4 stream ends that are not terminal
    stream_ends = np.arange(149, n, 150)
    tout = np.flatnonzero(arrays["timeouts"])
    assert set(tout) == set(stream_ends[~term[stream_ends]])
    # continuity inside episodes; a fresh start (z near 1.25, small qvel) after each end
    cont = ~(term | arrays["timeouts"])[:-1]
    np.testing.assert_array_equal(arrays["next_observations"][:-1][cont],
                                  arrays["observations"][1:][cont])
    starts = np.flatnonzero(~cont) + 1
    np.testing.assert_allclose(arrays["observations"][starts, 0], 1.25, atol=0.02)
    assert np.all(np.abs(arrays["observations"][starts, 5:]) < 0.01)
    # metadata
    assert m["level"] == "random" and m["collection"]["transitions"] == n
    assert m["physics"] == {"iterations": 1, "ls_iterations": 4}
    rets, _ = _loop_episodes(arrays["rewards"], term, arrays["timeouts"])
    np.testing.assert_allclose(m["behaviour"]["mean_return"], np.mean(rets), rtol=1e-5)
    assert m["behaviour"]["episodes_complete"] == term.sum()


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="unknown level"):
        collect.collect("hopper", "expert-ish", 100, str(tmp_path / "x.hdf5"))
    with pytest.raises(ValueError, match="known environments"):
        collect.collect("ant", "random", 100, str(tmp_path / "x.hdf5"))
    assert not (tmp_path / "x.hdf5").exists()


# ---------------------------------------------------------------------------------------------
# behaviour policies as files, and `collect score`

_SCORE_RE = r"normalised score (-?[\d.]+) ± ([\d.]+) \(return (-?[\d.]+) over (\d+) episodes\)"


def test_score_line_matches_numpy():
    import re

    from order_jax.data import behaviour

    returns = [3100.0, 2950.5, 3300.25, 120.0]
    line = behaviour.score_line(behaviour.score_summary("hopper", returns))
    m = re.fullmatch(_SCORE_RE, line)
    assert m, line
    # D4RL's hopper reference returns (random -20.272305, expert 3234.3), written out here
    norm = [100 * (r + 20.272305) / (3234.3 + 20.272305) for r in returns]
    mean = sum(norm) / 4
    se = (sum((x - mean) ** 2 for x in norm) / 3) ** 0.5 / 2
    assert float(m.group(1)) == pytest.approx(round(mean, 1))
    assert float(m.group(2)) == pytest.approx(round(se, 1))
    assert float(m.group(3)) == pytest.approx(round(sum(returns) / 4, 1))
    assert m.group(4) == "4"
    with pytest.raises(ValueError, match="at least 2 episodes"):
        behaviour.score_summary("hopper", [1.0])


def test_shipped_policy_files_name_what_they_hold():
    from order_jax.data import behaviour

    # the shipped pairs and, in sub-folders, the earlier pairs kept for the data made from them
    files = [(root, name) for root, _, names in os.walk(behaviour.POLICY_DIR)
             for name in sorted(names) if name.endswith(".json")]
    assert any(root != behaviour.POLICY_DIR for root, _ in files)
    for root, name in files:
        env, role = name[:-5].split("-", 1)
        with open(os.path.join(root, name)) as f:
            info = __import__("json").load(f)
        assert info["env"] == env and info["role"] == role
        for k in ("seed", "step", "physics"):
            assert k in info, (name, k)
        trainer = info.get("trainer", "ppo")
        assert trainer in info, (name, "training settings")
        assert "eval_return" in info or "ppo_eval_return" in info
        assert os.path.exists(os.path.join(root, name[:-5] + ".msgpack"))


def test_policy_file_with_wrong_env_refused(tmp_path):
    import json
    import shutil

    from order_jax.data import behaviour

    src = behaviour.policy_path("hopper", "medium")
    shutil.copy(src, tmp_path / "walker2d-medium.msgpack")
    with open(os.path.splitext(src)[0] + ".json") as f:
        info = json.load(f)
    (tmp_path / "walker2d-medium.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="field 'env'"):
        behaviour.load_behaviour("walker2d", "medium", str(tmp_path))
    with pytest.raises(ValueError, match="no behaviour policy"):
        behaviour.load_behaviour("walker2d", "expert", str(tmp_path))


@pytest.mark.slow  # one MJX rollout compile, and the loop's step and policy compiles
def test_score_cli_returns_match_a_plain_loop(tmp_path, capsys):
    """`collect score` (behaviour.rollout_returns: vmap over episodes, lax.scan over steps)
    against an independent loop: one env at a time, Python steps, the evaluator's key schedule.
    Episodes are capped at 40 steps (--max-steps): the check is per step, and a full 1000-step
    scan is a compile and a run of its own at the tests' XLA level 0 (the CLI at 1000 steps
    beside this loop at 40, as two tests: 186 s; this test: 79 s; 2 cores, two trainings beside)."""
    import json
    import re

    import jax
    import jax.numpy as jnp

    from order_jax.data import behaviour
    from order_jax.envs import make_env

    out = tmp_path / "score.json"
    assert collect.main(["score", "--env", "hopper", "--level", "medium", "--episodes", "2",
                         "--seed", "7", "--max-steps", "40", "--json", str(out)]) == 0
    printed = capsys.readouterr().out.strip().splitlines()
    m = re.fullmatch(_SCORE_RE, printed[-1])
    assert m, printed[-1]
    assert "episodes capped at 40 steps" in printed[-2]
    summary = json.load(open(out))
    rets = np.array(summary["returns"])
    assert m.group(4) == "2" and summary["max_steps"] == 40 and rets.shape == (2,)
    assert float(m.group(3)) == pytest.approx(round(rets.mean(), 1))

    pol = behaviour.load_behaviour("hopper", "medium")
    env = make_env("hopper")
    step, reset = jax.jit(env.step), jax.jit(env.reset)
    act = jax.jit(pol.act)
    lengths = []
    for i, k in enumerate(jax.random.split(jax.random.PRNGKey(7), 2)):
        k0, k = jax.random.split(k)
        s = reset(k0)
        total, n = 0.0, 0
        for _ in range(40):
            k, ka = jax.random.split(k)
            s = step(s, jnp.clip(act(pol.params, s.obs, ka), -1.0, 1.0))
            total += float(s.reward)
            n += 1
            if float(s.done) > 0:
                break
        lengths.append(n)
        assert summary["lengths"][i] == n
        assert rets[i] == pytest.approx(total, rel=1e-3, abs=1e-2)
    assert summary["mean_length"] == pytest.approx(np.mean(lengths))
    # a --policies folder without the ENV-LEVEL policy file is refused
    assert collect.main(["score", "--env", "hopper", "--level", "medium", "--policies",
                         str(tmp_path)]) == 2
    with pytest.raises(SystemExit) as e:
        collect.main(["score", "--env", "hopper", "--level", "medium", "--max-steps", "0"])
    assert e.value.code == 2 and "--max-steps must be >= 1, got 0" in capsys.readouterr().err


def _fake_sac_run(run_dir, steps=(1000, 2000, 3000), returns=(100.0, 900.0, 2800.0), run_seed=0):
    """A SAC run directory as `collect train` leaves it (config, actor checkpoints, curve,
    replay files), with untrained hopper-sized actors and a synthetic replay."""
    import json

    import jax

    from order_jax.data import sac
    from order_jax.envs import get_spec

    spec = get_spec("hopper")
    st = sac.SACSettings(total_steps=3000, eval_every=1000)
    os.makedirs(os.path.join(run_dir, "ckpt"))
    os.makedirs(os.path.join(run_dir, "replay"))
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(sac.run_config("hopper", run_seed, st, spec.physics.as_dict()), f)
    rng = np.random.default_rng(0)
    lines = []
    for i, (s, r) in enumerate(zip(steps, returns)):
        params = sac._actor_module(st, spec.act_dim).init(jax.random.PRNGKey(i),
                                                           np.zeros((1, spec.obs_dim)))
        with open(os.path.join(run_dir, "ckpt", f"step_{s:010d}.msgpack"), "wb") as f:
            f.write(sac.actor_to_bytes(params))
        lines.append(json.dumps({"step": s, "eval_return": r, "wall_s": 1.0 * s}))
        n = 1000
        term = rng.random(n) < 0.01
        chunk = {"observations": rng.normal(size=(n, 11)).astype(np.float32),
                 "actions": rng.uniform(-1, 1, (n, 3)).astype(np.float32),
                 "rewards": rng.normal(size=n).astype(np.float32),
                 "next_observations": rng.normal(size=(n, 11)).astype(np.float32),
                 "terminals": term, "timeouts": np.zeros(n, bool)}
        np.savez(os.path.join(run_dir, "replay", f"chunk_{s - 1000:010d}.npz"), **chunk)
    with open(os.path.join(run_dir, "progress.jsonl"), "w") as f:
        f.write("\n".join(lines) + "\n")
    return st


def test_medium_replay_of_a_sac_run_is_its_replay(tmp_path):
    run = str(tmp_path / "run")
    _fake_sac_run(run)
    out = tmp_path / "mr.hdf5"
    # best 2800 -> medium = the checkpoint nearest 2800 / 3 = 933: step 2000
    meta = collect.collect("hopper", "medium-replay", None, str(out), run_dir=run,
                           log=lambda s: None)
    arrays, m = read_dataset(str(out), env="hopper")
    ref = {k: [] for k in arrays}
    for name in ("chunk_0000000000.npz", "chunk_0000001000.npz"):  # steps [0, 2000)
        with np.load(os.path.join(run, "replay", name)) as z:
            for k in ref:
                ref[k].append(z[k])
    for k, v in ref.items():
        v = np.concatenate(v)
        if k == "timeouts":
            v = v.copy()
            v[-1] = not ref["terminals"][-1][-1]  # the episode running at the checkpoint
        np.testing.assert_array_equal(arrays[k], v, err_msg=k)
    assert m["collection"]["medium_checkpoint"] == {"step": 2000, "eval_return": 900.0}
    assert m["collection"]["trainer"] == "sac" and meta["collection"]["transitions"] == 2000
    with pytest.raises(ValueError, match="leave --transitions out"):
        collect.collect("hopper", "medium-replay", 500, str(tmp_path / "x.hdf5"), run_dir=run,
                        log=lambda s: None)
    with pytest.raises(ValueError, match="needs --run-dir"):
        collect.collect("hopper", "medium-replay", None, str(tmp_path / "x.hdf5"),
                        policies=str(tmp_path), log=lambda s: None)
    assert not (tmp_path / "x.hdf5").exists()


def test_export_of_a_sac_run_loads_back(tmp_path):
    from order_jax.data import behaviour

    run = str(tmp_path / "run")
    _fake_sac_run(run, run_seed=7)
    src = collect._policy_source("hopper", "medium", run_dir=run, policies=None, seed=0,
                                 settings=None, no_train=True, medium_fraction=1 / 3,
                                 medium_return=None, medium_step=None, log=lambda s: None)
    collect._export("hopper", src, str(tmp_path / "pol"), 0, lambda s: None)
    pol = behaviour.load_behaviour("hopper", "expert", str(tmp_path / "pol"))
    assert pol.info["trainer"] == "sac" and pol.info["step"] == 3000
    assert pol.info["eval_return"] == 2800.0 and pol.info["sac"]["batch_size"] == 256
    assert pol.info["seed"] == 7          # the run's training seed, not the recording seed 0
    with open(os.path.join(run, "ckpt", "step_0000003000.msgpack"), "rb") as a, \
            open(tmp_path / "pol" / "hopper-expert.msgpack", "rb") as b:
        assert a.read() == b.read()
    med = behaviour.load_behaviour("hopper", "medium", str(tmp_path / "pol"))
    assert med.info["step"] == 2000


def test_sac_run_under_other_physics_is_not_recorded(tmp_path):
    """A run trained under solver options other than the spec's (collect train --physics
    default) is refused for recording and export, nothing written; a PPO run refuses the
    option outright."""
    import json

    run = str(tmp_path / "run")
    _fake_sac_run(run)
    cpath = os.path.join(run, "config.json")
    cfg = json.load(open(cpath))
    assert cfg["physics"] == {"iterations": 1, "ls_iterations": 4}  # hopper's spec, by hand
    cfg["physics"] = {"iterations": 4, "ls_iterations": 50}
    json.dump(cfg, open(cpath, "w"))
    with pytest.raises(ValueError, match=r"config.json: physics .*'iterations': 4.* spec"):
        collect.collect("hopper", "medium-replay", None, str(tmp_path / "mr.hdf5"),
                        run_dir=run, log=lambda s: None)
    assert not (tmp_path / "mr.hdf5").exists()
    with pytest.raises(SystemExit) as e:
        collect.main(["train", "--env", "hopper", "--trainer", "ppo", "--physics", "default",
                      "--run-dir", str(tmp_path / "ppo")])
    assert e.value.code == 2 and not (tmp_path / "ppo").exists()


def test_ppo_run_is_read_and_exported_under_its_own_settings(tmp_path):
    """A PPO run trained under settings other than the env's defaults (here 101 evaluations
    over 10M steps, as `collect train --ppo-evals 101 --steps 10000000`) is read, chosen from
    and exported under the settings its config.json records, not the defaults; options that
    contradict them with --no-train are refused, naming the file."""
    import dataclasses
    import json

    import jax

    from order_jax.data import behaviour, ppo

    st = dataclasses.replace(ppo.default_ppo_settings("hopper"), num_timesteps=10_000_000,
                             num_evals=101, hidden=(16, 16))
    assert st != ppo.default_ppo_settings("hopper")
    run = tmp_path / "ppo"
    (run / "ckpt").mkdir(parents=True)
    json.dump({"env": "hopper", "seed": 3, "ppo": st.as_dict()}, open(run / "config.json", "w"))
    lines = []
    for i, (step, ret) in enumerate(((102400, 500.0), (204800, 3300.0), (307200, 1200.0))):
        params = jax.tree_util.tree_map(lambda x, i=i: x + i, ppo._param_template("hopper", st))
        (run / "ckpt" / f"step_{step:010d}.msgpack").write_bytes(ppo.params_to_bytes(params))
        lines.append(json.dumps({"step": step, "eval_return": ret, "wall_s": 1.0}))
    (run / "progress.jsonl").write_text("\n".join(lines) + "\n")
    src = collect._policy_source("hopper", "expert", run_dir=str(run), policies=None, seed=0,
                                 settings=None, no_train=True, medium_fraction=1 / 3,
                                 medium_return=None, medium_step=None, log=lambda s: None)
    assert src["settings"] == st.as_dict() and src["collection"]["ppo"]["num_evals"] == 101
    collect._export("hopper", src, str(tmp_path / "pol"), 0, lambda s: None)
    exp = behaviour.load_behaviour("hopper", "expert", str(tmp_path / "pol"))
    assert exp.info["ppo"]["num_timesteps"] == 10_000_000 and exp.info["step"] == 204800
    assert exp.info["seed"] == 3 and exp.info["ppo"]["hidden"] == [16, 16]
    # medium: nearest 3300 / 3 = 1100 among the checkpoints up to the best -> 500 at 102400
    assert behaviour.load_behaviour("hopper", "medium", str(tmp_path / "pol")).info["step"] == 102400
    with pytest.raises(ValueError, match=r"config.json: ppo settings .* --no-train"):
        collect._policy_source("hopper", "expert", run_dir=str(run), policies=None, seed=0,
                               settings=ppo.default_ppo_settings("hopper"), no_train=True,
                               medium_fraction=1 / 3, medium_return=None, medium_step=None,
                               log=lambda s: None)


@pytest.mark.slow  # one recorder compile
def test_expert_level_from_shipped_policies(tmp_path):
    out = tmp_path / "he.hdf5"
    collect.collect("hopper", "expert", 400, str(out), policies=os.path.join(ASSETS, "policies"),
                    num_envs=4, log=lambda s: None)
    arrays, m = read_dataset(str(out), env="hopper")
    assert arrays["rewards"].shape == (400,)
    with open(os.path.join(ASSETS, "policies", "hopper-expert.json")) as f:
        assert m["collection"]["policies"]["expert"]["step"] == __import__("json").load(f)["step"]
    rets, _ = _loop_episodes(arrays["rewards"], arrays["terminals"], arrays["timeouts"])
    if len(rets):
        np.testing.assert_allclose(m["behaviour"]["mean_return"], np.mean(rets), rtol=1e-5)
    # an expert hopper stays up: its 100-step streams hold (almost) no falls
    assert arrays["terminals"].sum() <= 1


def test_stats_cli_on_the_embedded_dataset(tmp_path):
    import json

    out = tmp_path / "stats.json"
    assert collect.main(["stats", EMBEDDED, "--json", str(out)]) == 0
    row = json.load(open(out))["datasets"][0]
    _, meta = read_dataset(EMBEDDED)
    assert row["transitions"] == 180000 and row["level"] == "medium"
    assert row["episodes_complete"] == meta["behaviour"]["episodes_complete"]
    assert row["mean_return"] == pytest.approx(meta["behaviour"]["mean_return"], rel=1e-9)
    assert collect.main(["stats", str(tmp_path / "missing.hdf5")]) == 2


@pytest.mark.slow  # a brax PPO compile and one recorder compile
def test_ppo_run_at_a_toy_size_trains_checkpoints_and_records_its_levels(tmp_path):
    """The PPO path of `collect`: a toy brax PPO run (a few hundred env steps) writes one
    checkpoint per evaluation with its progress line; `medium` records the checkpoint the rule
    picks (choose_checkpoints, tested above) and `medium-replay` every checkpoint up to it, an
    equal share each; the metadata's returns equal a numpy loop over the recorded arrays, and a
    second call reuses the finished run instead of training again. The env is the point mass of
    maze2d-umaze-dense (the driver is the same for every env; its reward is dense, so returns
    differ): at the tests' XLA level 0 its training and recording took 75 s against hopper's
    148 s (one process, 2 cores), most of it brax's compiles. (The collect CLI sends maze2d to
    its waypoint planner; the PPO path is reached here through the Python API.)"""
    settings = collect.PPOSettings(num_timesteps=480, num_evals=3, num_envs=8, unroll_length=5,
                                   batch_size=8, num_minibatches=2, num_updates_per_batch=1,
                                   hidden=(16, 16), num_eval_envs=4, episode_length=50)
    run = str(tmp_path / "ppo")
    logs = []
    env = "maze2d-umaze-dense"
    ck = collect.train_behaviour(env, run, settings, seed=0, log=logs.append)
    assert len(ck) >= 2 and [c["step"] for c in ck] == sorted({c["step"] for c in ck})
    assert os.path.exists(os.path.join(run, "DONE"))
    assert all(np.isfinite(c["eval_return"]) for c in ck)
    chosen = collect.choose_checkpoints(ck, "medium")
    # 2 envs per replayed checkpoint: medium (1 policy x 2R envs x 320 steps) and medium-replay
    # (R policies x 2 envs x 320 steps) then share one compiled recorder; 320 steps a stream
    # hold a whole 300-step maze2d-umaze episode, so the returns check below has episodes.
    num_envs = 2 * len(chosen["replay"])
    n = 320 * num_envs
    for level in ("medium", "medium-replay"):
        out = tmp_path / f"{level}.hdf5"
        meta = collect.collect(env, level, n, str(out), run_dir=run, settings=settings,
                               num_envs=num_envs, log=logs.append)
        arrays, m = read_dataset(str(out), env=env)
        assert arrays["observations"].shape == (n, 4) and m["level"] == level
        assert m["collection"]["trainer"] == "ppo" and meta["collection"]["transitions"] == n
        parts = m["behaviour"]["parts"]
        if level == "medium":
            assert [p["checkpoint_step"] for p in parts] == [chosen["medium"]["step"]]
        else:
            want = [c["step"] for c in chosen["replay"]]
            assert [p["checkpoint_step"] for p in parts] == want
            assert [p["n"] for p in parts] == [n // len(want) + (i < n % len(want)) for i in range(len(want))]
        rets, _ = _loop_episodes(arrays["rewards"], arrays["terminals"], arrays["timeouts"], limit=300)
        assert len(rets) == num_envs                   # one whole episode per stream
        np.testing.assert_allclose(m["behaviour"]["mean_return"], np.mean(rets), rtol=1e-5)
        assert m["behaviour"]["episodes_complete"] == len(rets)
    again = collect.train_behaviour(env, run, settings, seed=0, log=logs.append)
    assert [c["step"] for c in again] == [c["step"] for c in ck]
