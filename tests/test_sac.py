"""SAC behaviour trainer (order_jax/data/sac.py) on a tiny pure-jnp env: it learns a bandit's
known optimum, its squashed log-density matches a numpy change of variables, and a run stopped
half way and resumed gives the same bytes as an uninterrupted one."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from order_jax.data import sac


@struct.dataclass
class _State:
    obs: jnp.ndarray
    reward: jnp.ndarray
    done: jnp.ndarray
    pos: jnp.ndarray  # the same array as obs, as brax's pipeline_state.q is its qpos


class _Bandit:
    """One-step episodes with a constant observation; reward -(a - 0.3)^2 per action
    dimension, so the best action is 0.3 whatever the entropy bonus's pull towards 0."""

    def __init__(self, episode_done: bool = True):
        self.episode_done = episode_done

    def reset(self, key):
        obs = 1.0 + 0.0 * jax.random.uniform(key, (2,))
        return _State(obs=obs, reward=jnp.float32(0.0), done=jnp.float32(0.0), pos=obs)

    def step(self, state, action):
        r = -jnp.sum((action - 0.3) ** 2) * 10.0
        done = jnp.float32(1.0 if self.episode_done else 0.0)
        obs = state.obs + 0.01 * jnp.sum(action)  # next obs depends on the action
        return _State(obs=obs, reward=r, done=done, pos=obs)


def _settings(**kw):
    base = dict(total_steps=3000, hidden=(32, 32), batch_size=64, learning_rate=3e-3,
                buffer_size=5000, learning_starts=200, num_envs=1, eval_every=500,
                eval_episodes=4, episode_length=1)
    base.update(kw)
    return sac.SACSettings(**base)


def test_squashed_log_prob_matches_change_of_variables():
    mean = jnp.array([[0.3, -1.2, 2.5]])
    log_std = jnp.array([[-0.5, 0.2, -1.0]])
    key = jax.random.PRNGKey(3)
    a, logp = sac.squashed_sample(mean, log_std, key)
    # independent reference: u from the same noise, Gaussian density / |d tanh/du| in numpy
    u = np.asarray(mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape), np.float64)
    m, s = np.asarray(mean, np.float64), np.exp(np.asarray(log_std, np.float64))
    ref = np.sum(-0.5 * ((u - m) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi)
                 - np.log(1.0 - np.tanh(u) ** 2), axis=-1)
    np.testing.assert_allclose(np.asarray(a), np.tanh(u), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(logp), ref, rtol=1e-4, atol=1e-4)


@pytest.mark.slow  # compiles a SAC chunk (tens of seconds on 2 cores)
def test_learns_bandit_optimum(tmp_path):
    st = _settings()
    prog = sac.train_sac("bandit", str(tmp_path / "run"), st, seed=0, env_obj=_Bandit(),
                         obs_dim=2, act_dim=2, log=lambda s: None)
    assert [p["step"] for p in prog] == list(range(500, 3001, 500))
    params = sac.load_actor(str(tmp_path / "run" / "ckpt" / "step_0000003000.msgpack"), 2, 2, st)
    a = sac.make_act(st, 2, deterministic=True)(params, jnp.ones((2,)), None)
    np.testing.assert_allclose(np.asarray(a), [0.3, 0.3], atol=0.1)
    # the first random-action interval scores about E[-(U-0.3)^2]*20 = -(1/3 + 0.09)*20 = -8.5;
    # the trained policy is far better
    assert prog[-1]["eval_return"] > -1.5
    assert os.path.exists(tmp_path / "run" / "DONE")


@pytest.mark.slow  # compiles a SAC chunk (tens of seconds on 2 cores)
def test_resume_gives_same_bytes(tmp_path):
    st = _settings(total_steps=1500, learning_starts=100, buffer_size=700)  # buffer wraps
    env = _Bandit(episode_done=False)  # 1-step timeouts (bootstrapped) instead of terminals
    kw = dict(env_obj=env, obs_dim=2, act_dim=2, log=lambda s: None)
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    sac.train_sac("bandit", a, st, seed=1, **kw)
    sac.train_sac("bandit", b, st, seed=1, stop_after=1000, **kw)
    assert not os.path.exists(os.path.join(b, "DONE"))
    # a kill between the progress line and the state write: a progress line ahead of the state
    with open(os.path.join(b, "progress.jsonl"), "a") as f:
        f.write(json.dumps({"step": 1500, "eval_return": 0.0, "wall_s": 0.0}) + "\n")
    sac.train_sac("bandit", b, st, seed=1, **kw)
    for name in ("state.npz", "ckpt/step_0000001500.msgpack", "replay/chunk_0000001000.npz"):
        with open(os.path.join(a, name), "rb") as fa, open(os.path.join(b, name), "rb") as fb:
            assert fa.read() == fb.read(), name
    pa = [json.loads(x) for x in open(os.path.join(a, "progress.jsonl"))]
    pb = [json.loads(x) for x in open(os.path.join(b, "progress.jsonl"))]
    assert [p["step"] for p in pb] == [500, 1000, 1500]
    assert [p["eval_return"] for p in pa] == [p["eval_return"] for p in pb]
    # the replay files are the run's transitions in order: 1500 of them, rewards = -10 sum (a-.3)^2
    rep = sac.read_replay(b, 1500)
    np.testing.assert_allclose(rep["rewards"], -10 * np.sum((rep["actions"] - 0.3) ** 2, -1),
                               rtol=1e-5, atol=1e-5)
    assert rep["timeouts"].all() and not rep["terminals"].any()


@pytest.mark.slow  # compiles a SAC chunk (tens of seconds on 2 cores)
def test_other_run_refused_and_extension(tmp_path):
    st = _settings(total_steps=500)
    kw = dict(env_obj=_Bandit(), obs_dim=2, act_dim=2, log=lambda s: None)
    sac.train_sac("bandit", str(tmp_path), st, seed=0, **kw)
    try:
        sac.train_sac("bandit", str(tmp_path), st, seed=5, **kw)
    except ValueError as e:
        assert "config.json" in str(e) and "different run" in str(e)
    else:
        raise AssertionError("a run dir of another seed was accepted")
    # a finished run is extended by asking for more steps (the one setting that may change)
    assert os.path.exists(tmp_path / "DONE")
    prog = sac.train_sac("bandit", str(tmp_path), _settings(total_steps=1000), seed=0, **kw)
    assert [p["step"] for p in prog] == [500, 1000] and os.path.exists(tmp_path / "DONE")


_KILL_SCRIPT = '''
import sys
sys.path.insert(0, {repo!r})
sys.path.insert(0, {tests!r})
import test_sac as t
from order_jax.data import sac
st = t._settings(total_steps=4000, learning_starts=100, buffer_size=1500, eval_every=250)
sac.train_sac("bandit", sys.argv[1], st, seed=2, env_obj=t._Bandit(episode_done=False),
              obs_dim=2, act_dim=2, log=lambda s: None)
'''


@pytest.mark.slow  # three subprocess compiles
def test_kill_9_then_resume_gives_same_bytes(tmp_path):
    """SIGKILL a run part way (wherever it happens to be: mid-update, mid-write), resume it,
    and compare with an uninterrupted run: the same final state, checkpoints and curve."""
    import signal
    import subprocess
    import sys
    import time

    here = os.path.dirname(os.path.abspath(__file__))
    script = tmp_path / "run.py"
    script.write_text(_KILL_SCRIPT.format(repo=os.path.dirname(here), tests=here))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    subprocess.run([sys.executable, str(script), a], check=True, env=env)
    proc = subprocess.Popen([sys.executable, str(script), b], env=env)
    prog = os.path.join(b, "progress.jsonl")
    deadline = time.time() + 600
    while time.time() < deadline and proc.poll() is None:
        if os.path.exists(prog) and len(open(prog).read().splitlines()) >= 3:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    n_before = len(open(prog).read().splitlines())
    assert not os.path.exists(os.path.join(b, "DONE")) and n_before < 16
    subprocess.run([sys.executable, str(script), b], check=True, env=env)
    for name in ("state.npz", "ckpt/step_0000004000.msgpack", "replay/chunk_0000003750.npz"):
        with open(os.path.join(a, name), "rb") as fa, open(os.path.join(b, name), "rb") as fb:
            assert fa.read() == fb.read(), name
    pa = [json.loads(x) for x in open(os.path.join(a, "progress.jsonl"))]
    pb = [json.loads(x) for x in open(prog)]
    assert [p["step"] for p in pb] == list(range(250, 4001, 250))
    assert [p["eval_return"] for p in pa] == [p["eval_return"] for p in pb]


def test_physics_option_reaches_the_mjx_env_and_config(tmp_path, monkeypatch):
    """physics='default' builds the MJX env with MuJoCo's solver defaults (iterations 4 /
    line search 50; hopper's spec uses 1 / 4) and records them, so resuming the run under the
    spec's physics is refused. stop_after=0 and no train state (init_state's eager MJX reset
    costs ~40 s here and is not what is tested): the run is set up, nothing compiled."""
    st = _settings(total_steps=40, learning_starts=20, eval_every=40, eval_episodes=1,
                   episode_length=5, batch_size=8, hidden=(8,))
    seen = []
    from order_jax import envs
    make = envs.make_env

    def spy(name, physics=None, **kw):
        env = make(name, physics, **kw)
        seen.append(env.sys.opt)
        return env

    monkeypatch.setattr(envs, "make_env", spy)
    monkeypatch.setattr(sac, "init_state", lambda *a, **k: {})
    sac.train_sac("hopper", str(tmp_path), st, seed=0, physics="default", stop_after=0,
                  log=lambda s: None)
    assert (int(seen[0].iterations), int(seen[0].ls_iterations)) == (4, 50)
    cfg = json.load(open(tmp_path / "config.json"))
    assert cfg["physics"] == {"iterations": 4, "ls_iterations": 50}
    with pytest.raises(ValueError, match="different run"):
        sac.train_sac("hopper", str(tmp_path), st, seed=0, stop_after=0, log=lambda s: None)
