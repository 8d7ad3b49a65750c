"""Smoke test of benchmarks/bench_core.py and checks of its FLOP counting and table helpers.

The smoke test runs `bench_core.py --quick` in a subprocess (as CI and a user would) and
checks that the tables come out with the expected rows and finite, positive numbers. No
timing is asserted: speed goes in docs/BENCHMARKS.md, not in tests.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH = os.path.join(ROOT, "benchmarks")
sys.path.insert(0, BENCH)

import _common  # noqa: E402
import bench_core  # noqa: E402

EXPECTED_ROWS = [
    ("quantize", "vq.quantize_factors"),
    ("masks", "masks.sample_masks"),
    ("masks", "masks.training_masks"),
    ("iql", "iql.update, 1 per call (device batch)"),
    ("iql", "iql.make_train, 5 per call (scan)"),
    ("iql", "reference structure: host numpy sample + 1 jit call/update"),
    ("proxy", "proxy.logits (GRU lax.scan over T)"),
    ("proxy", "proxy.logits_from_indices (codes precomputed)"),
    ("proxy", "scan -> code indices"),
    ("proxy", "peer: Python loop of jitted proxy.step"),
]


def _finite_positive(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def _table_cells(stdout: str, block: str, variant: str):
    for line in stdout.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) >= 2 and cells[0] == block and cells[1] == variant:
            return cells
    return None


@pytest.mark.slow
def test_bench_core_quick_prints_tables(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [sys.executable, os.path.join(BENCH, "bench_core.py"), "--quick", "--json", str(out)],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    text = proc.stdout
    assert "Measured peak (float32 matmul in jax" in text
    assert "Measured peak (bfloat16 matmul, float32 accumulation)" in text
    header = _table_cells(text, "block", "variant")
    assert header is not None and "calls/s" in header and "% peak" in header

    # Every expected row is printed, and its calls/s and items/s cells are numbers.
    for block, variant in EXPECTED_ROWS:
        cells = _table_cells(text, block, variant)
        assert cells is not None, f"row {block} / {variant} missing from:\n{text}"
        for col in ("calls/s", "items/s"):
            value = cells[header.index(col)]
            assert value not in ("—", "nan", "inf"), (block, variant, col, value)

    data = json.loads(out.read_text())
    rows = {(r["block"], r["variant"]): r for r in data["rows"]}
    for key in EXPECTED_ROWS:
        r = rows[key]
        assert _finite_positive(r["calls_per_s"]) and _finite_positive(r["items_per_s"]), r
        assert _finite_positive(r["flops_per_call"]) and _finite_positive(r["gflops"]), r
        assert r["peak_share"] is not None and math.isfinite(r["peak_share"]), r
    assert _finite_positive(data["info"]["peak"]["gflops"]) and _finite_positive(data["info"]["peak_bf16"]["gflops"])

    # Peer comparisons: finite ratios, except d3rlpy, which is either measured or skipped
    # with a message saying how to install it.
    comparisons = {(p["comparison"], p["peer"]): p for p in data["peers"]}
    assert any(p["peer"].startswith("reference JAX IQL") for p in data["peers"])
    assert any(p["comparison"].startswith("proxy encoder") for p in data["peers"])
    for p in comparisons.values():
        if p["peer_rate"] is None:
            assert p["peer"].startswith("d3rlpy"), p
            assert any("d3rlpy peer skipped" in n and ".[bench]" in n for n in data["notes"])
        else:
            assert _finite_positive(p["ratio"]), p
    # The scanned proxy and the Python loop of steps compute the same network.
    proxy_cmp = next(p for p in data["peers"] if p["comparison"].startswith("proxy encoder"))
    agree = float(proxy_cmp["note"].split(":")[1].strip().rstrip("%"))
    assert agree > 99.0, proxy_cmp


def test_mlp_flops_counts_forward_and_backward():
    fwd, bwd = _common.mlp_flops(4, (3, 5, 2))
    assert fwd == 2 * 4 * (3 * 5 + 5 * 2)
    # weight grads of both layers + input grad of the second layer only
    assert bwd == 2 * 4 * (3 * 5 + 5 * 2) + 2 * 4 * 5 * 2


@pytest.mark.slow
def test_iql_flop_formula_matches_xla_count():
    """The shape-counted matmul FLOPs of one update agree with XLA's own count of the program
    (which also counts elementwise ops and Adam, so it may exceed the formula a little)."""
    import functools

    import jax

    from order_jax import iql

    B, hidden = 64, (64, 64)
    cfg = iql.IQLConfig(hidden=hidden, batch_size=B)
    state = iql.init(jax.random.key(0), cfg, bench_core.OBS_DIM, bench_core.ACT_DIM)
    host = bench_core.synthetic_transitions(B)
    batch = iql.Batch(*(jax.numpy.asarray(host[k]) for k in iql.Batch._fields))
    _, _, xla = _common.compile_aot(functools.partial(iql.update, cfg), state, batch, jax.random.key(1))
    formula = bench_core.iql_update_flops(B, hidden, bench_core.OBS_DIM, bench_core.ACT_DIM)
    assert xla is not None, "XLA's CPU backend (the pinned jax) reported no cost analysis"
    assert 0.95 * formula <= xla <= 1.6 * formula, (formula, xla)


def test_markdown_table_and_bad_arguments():
    table = _common.markdown_table(["a", "b"], [["x", 1234.5], ["y", None]])
    lines = table.splitlines()
    assert lines[0].startswith("| a") and set(lines[1]) <= {"|", "-"}
    assert "1.23k" in lines[2] and "—" in lines[3]
    with pytest.raises(ValueError, match="row has 1 cells"):
        _common.markdown_table(["a", "b"], [["x"]])
    with pytest.raises(ValueError, match="repeats"):
        _common.measure(lambda: None, repeats=0)
    with pytest.raises(SystemExit):
        bench_core.parse_args(["--blocks", "quantize,nope"])
    with pytest.raises(SystemExit):
        bench_core.parse_args(["--torch-threads", "0"])


@pytest.mark.slow
def test_bench_paper_quick_projects_every_phase(tmp_path):
    """bench_paper.py --quick --seeds 2 in a subprocess: one row per pipeline phase, positive
    finite rates (updates per second summed over the seeds), and projected seconds = steps x
    seeds / rate, divided back per seed in the last line (no timing asserted)."""
    out = tmp_path / "paper.json"
    run = subprocess.run([sys.executable, os.path.join(BENCH, "bench_paper.py"), "--quick", "--seeds", "2",
                          "--out", str(out)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert run.returncode == 0, run.stderr[-2000:]
    rows = json.loads(out.read_text())["rows"]
    assert [r["phase"] for r in rows] == ["vq", "head", "raw", "proxy"]
    for r in rows:
        assert math.isfinite(r["updates_per_s"]) and r["updates_per_s"] > 0
        assert r["projected_s"] == pytest.approx(2 * r["steps"] / r["updates_per_s"])
    assert "| tiny   | proxy" in run.stdout or "| tiny | proxy" in run.stdout
    total_h = sum(r["projected_s"] for r in rows) / 3600
    last = run.stdout.strip().splitlines()[-1]
    assert "for 2 seed(s)" in last and f"{total_h / 2:.2f} h per seed" in last, last


@pytest.mark.slow
def test_bench_eval_quick_prints_the_three_peers_and_the_ratio(tmp_path):
    out = tmp_path / "bench_eval.json"
    env = dict(os.environ)
    env["XLA_FLAGS"] = os.environ.get("ORDER_JAX_TEST_XLA_FLAGS", "")
    r = subprocess.run([sys.executable, os.path.join(BENCH, "bench_eval.py"), "--quick", "--batch", "8",
                        "--steps", "12", "--out", str(out)], capture_output=True, text=True,
                       timeout=1800, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    lines = r.stdout.strip().splitlines()
    for peer in ("mjx sweep", "mujoco.batch", "one episode at a time"):
        assert any(line.startswith(peer) for line in lines), peer
    assert lines[-1].startswith("sweep / mujoco.batch = ")
    doc = json.loads(out.read_text())
    rates = doc["env_steps_per_s"]
    assert all(_finite_positive(x) for x in rates["mjx_sweep"] + rates["mujoco_batch"])
    assert _finite_positive(rates["one_at_a_time"])
    ratio = float(lines[-1].split("=")[1])
    assert abs(ratio - doc["sweep_over_mujoco_batch"]) < 0.006


def _np_gru(g, h0, xs, resets):
    """flax GRUCell's equations as a numpy loop over time: r, z gates, n with r on the recurrent
    part (its bias inside), h' = (1 - z) n + z h; h zeroed where an episode starts."""
    sig = lambda v: 1.0 / (1.0 + np.exp(-v))  # noqa: E731
    k = {n: np.asarray(g[n]["kernel"], np.float64) for n in ("ir", "iz", "in", "hr", "hz", "hn")}
    b = {n: np.asarray(g[n]["bias"], np.float64) for n in ("ir", "iz", "in", "hn")}
    h, out = np.asarray(h0, np.float64), []
    for t in range(xs.shape[1]):
        x = np.asarray(xs[:, t], np.float64)
        h = np.where(np.asarray(resets[:, t])[:, None] > 0, 0.0, h)
        r = sig(x @ k["ir"] + b["ir"] + h @ k["hr"])
        z = sig(x @ k["iz"] + b["iz"] + h @ k["hz"])
        n = np.tanh(x @ k["in"] + b["in"] + r * (h @ k["hn"] + b["hn"]))
        h = (1 - z) * n + z * h
        out.append(h)
    return h, np.stack(out, axis=1)


def test_fused_gru_gates_follow_the_gru_equations():
    """training_levers.fused_gru_scan (the cuDNN-layout form it times) against the GRU written
    out in numpy, on a flax GRUCell's parameters, with an episode start inside the window."""
    import flax.linen as nn
    import jax
    import training_levers

    B, T, F, H = 3, 6, 5, 4
    cell = nn.GRUCell(features=H)
    params = cell.init(jax.random.PRNGKey(0), np.zeros((1, H), np.float32), np.zeros((1, F), np.float32))
    # non-zero biases, so a bias in the wrong place shows
    params = jax.tree.map(lambda v: v + 0.3 * np.ones_like(v), params)
    rng = np.random.default_rng(0)
    xs = rng.normal(size=(B, T, F)).astype(np.float32)
    h0 = rng.normal(size=(B, H)).astype(np.float32)
    resets = np.zeros((B, T), np.float32)
    resets[1, 3] = 1.0
    carry, ys = training_levers.fused_gru_scan(params, h0, xs, resets)
    want_h, want_ys = _np_gru(params["params"], h0, xs, resets)
    np.testing.assert_allclose(np.asarray(ys), want_ys, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(carry), want_h, rtol=1e-5, atol=1e-6)


def test_stacked_twin_q_is_two_relu_mlps():
    """training_levers.stacked_twin_q against each critic's MLP written out in numpy."""
    import jax
    import training_levers
    from order_jax.nets import TwinQ

    rng = np.random.default_rng(1)
    s, a = rng.normal(size=(7, 4)).astype(np.float32), rng.normal(size=(7, 2)).astype(np.float32)
    params = TwinQ((8, 6)).init(jax.random.PRNGKey(2), s, a)
    q1, q2 = training_levers.stacked_twin_q((8, 6))(params, s, a)
    sa = np.concatenate([s, a], axis=1).astype(np.float64)
    for q, name in ((q1, "q1"), (q2, "q2")):
        layers = params["params"][name]
        x = sa
        for i in range(3):
            d = layers[f"Dense_{i}"]
            x = x @ np.asarray(d["kernel"], np.float64) + np.asarray(d["bias"], np.float64)
            x = np.maximum(x, 0.0) if i < 2 else x
        np.testing.assert_allclose(np.asarray(q), x[:, 0], rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_training_levers_quick_times_every_form_on_the_same_gradients(tmp_path):
    """training_levers.py --quick (in this process): a row per form, preset and shape; every
    float32 form's gradient within float rounding of the project's, the bfloat16 ones within
    bfloat16's; the project's form is its own reference (speed-up 1, same bits)."""
    import training_levers

    out = tmp_path / "levers.json"
    assert training_levers.main(["--quick", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())["rows"]
    forms = {(r["group"], r["form"]) for r in rows}
    assert forms == {(g, f) for g in ("proxy gradient", "proxy logits (forward)")
                     for f in ("today", "step_scan", "fused_gates", "bf16", "unroll_8")} | \
        {("twin-critic gradient", f) for f in ("today", "stacked", "bf16")}
    for r in rows:
        # bfloat16 keeps 8 bits of mantissa: through the GRU's steps its gradients drift by up to
        # ~8 % of the largest entry (tiny shapes); a wrong formula is off by the entry's size
        assert r["max_rel_diff"] < (0.25 if r["form"] == "bf16" else 1e-5), r
        assert _finite_positive(r["ms_median"]) and _finite_positive(r["speedup_median"])
        if r["form"] == "today":
            assert r["bitwise_equal"] and r["speedup_median"] == 1.0


def test_profile_phases_adam_alone_is_adam_on_every_train_state():
    """profile_phases' optimiser program: n Adam steps (gradient 1e-3 x params) on each
    TrainState found in a nested phase state, against a numpy loop of Adam's equations
    (optax defaults: b1 0.9, b2 0.999, eps 1e-8, bias-corrected); a parameter dict that is
    without an optimiser state (an IQL target network, the proxy's stream) is left out."""
    from typing import NamedTuple

    import jax
    import jax.numpy as jnp

    import profile_phases
    from order_jax import proxy, training

    class Phase(NamedTuple):
        a: training.TrainState
        b: proxy.ProxyState          # TrainState's fields and a stream
        target: dict

    rng = np.random.default_rng(0)
    pa = {"w": rng.normal(size=(3, 2)).astype(np.float32)}
    pb = {"k": rng.normal(size=4).astype(np.float32), "c": np.float32(0.5)}
    ts = lambda p: training.TrainState(jax.tree.map(jnp.asarray, p), None, jnp.zeros((), jnp.int32))  # noqa: E731
    state = Phase(ts(pa), proxy.ProxyState(*ts(pb), stream={"x": jnp.ones((7,))}), {"w": jnp.ones((100,))})
    assert len(profile_phases.train_states(state)) == 2
    n, lr = 5, 1e-4

    def numpy_adam(x):
        x, m, v = np.asarray(x, np.float64), 0.0, 0.0
        for t in range(1, n + 1):
            g = 1e-3 * x
            m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g * g
            x = x - lr * (m / (1 - 0.9 ** t)) / (np.sqrt(v / (1 - 0.999 ** t)) + 1e-8)
        return x.sum()

    want = sum(numpy_adam(x) for p in (pa, pb) for x in jax.tree.leaves(p))
    np.testing.assert_allclose(float(profile_phases.adam_only(state, n)), want, rtol=1e-6)


def test_unrolled_proxy_gradient_counts_every_gru_step():
    """profile_phases counts the proxy's FLOPs with its GRU scan unrolled whole: that count
    agrees with a shape count of every matmul (embed, T GRU steps, head; forward and
    backward), the rolled program's count misses the loop's T - 1 further steps, and the two
    programs give the same gradient."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from order_jax import proxy, vq

    B, T, M, K, D, A, H, E, F = 16, 16, 3, 8, 2, 1, 32, 32, 8
    vc = vq.VQConfig(num_codes=K, code_dim=D)
    vq_params = vq.init(jax.random.PRNGKey(0), vc, M)
    ks = jax.random.split(jax.random.PRNGKey(1), 3)
    idx = jax.random.randint(ks[0], (B, T, M), 0, K)
    mask = (jax.random.uniform(ks[1], (B, T, M)) > 0.5).astype(jnp.float32)
    pa = jax.random.normal(ks[2], (B, T, A))

    def grad_fn(cfg):
        def loss(p):
            lg = proxy.logits_from_indices(p, cfg, vq_params, idx, mask, pa)
            return proxy.masked_cross_entropy(lg, idx, mask)[0]
        return jax.grad(loss)

    rolled = proxy.ProxyConfig(hidden=H, embed=(E,), head=(F,))
    unrolled = dataclasses.replace(rolled, unroll=T)
    params = proxy.init(jax.random.PRNGKey(2), rolled, M, K, D, A)
    n = B * T
    embed = sum(_common.mlp_flops(n, (M * D + A, E)))
    gru_fwd = 3 * _common.dense_flops(n, E, H) + 3 * _common.dense_flops(n, H, H)
    gru = 3 * gru_fwd                       # forward, weight gradients, input gradients
    head_fwd, head_bwd = _common.mlp_flops(n, (H, F, M * K))
    head = head_fwd + head_bwd + _common.dense_flops(n, H, F)   # + the gradient into h
    formula = embed + gru + head
    _, _, xla_rolled = _common.compile_aot(grad_fn(rolled), params)
    _, _, xla_unrolled = _common.compile_aot(grad_fn(unrolled), params)
    assert 0.95 * formula <= xla_unrolled <= 1.6 * formula, (formula, xla_unrolled)
    assert xla_rolled < formula - 0.5 * gru, (formula, xla_rolled)   # T - 1 GRU steps uncounted
    for a, b in zip(jax.tree.leaves(grad_fn(rolled)(params)), jax.tree.leaves(grad_fn(unrolled)(params))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)


def test_gpu_script_wheels_follow_the_pins_and_refuse_unknown_modes():
    """benchmarks/gpu.sh carries brax and MuJoCo at pyproject.toml's pinned versions, and
    answers an unknown mode with its usage line and exit 2."""
    import re

    text = open(os.path.join(BENCH, "gpu.sh")).read()
    wheels = dict(w.split("==") for w in re.search(r'WHEELS="([^"]*)"', text).group(1).split())
    pins = dict(re.findall(r'"([A-Za-z0-9_.-]+)==([^"]+)"', open(os.path.join(ROOT, "pyproject.toml")).read()))
    for name in ("brax", "mujoco", "mujoco-mjx"):
        assert wheels[name] == pins[name], (name, wheels[name], pins[name])
    run = subprocess.run(["bash", os.path.join(BENCH, "gpu.sh"), "nonsense"], capture_output=True, text=True)
    assert run.returncode == 2 and "usage: bash benchmarks/gpu.sh" in run.stderr
