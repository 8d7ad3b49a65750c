"""Benchmarks of order-jax's jitted core against peers measured in the same run.

Blocks (each: calls/s and items/s after warm-up, median of repeats, compile time apart,
every timed call ends in `block_until_ready`):
  peak      float32 matmul in jax: this CPU's measured peak, the roofline's denominator (the
            bfloat16 peak, float32 accumulation, is measured and printed beside it)
  quantize  vq.quantize_factors: batch x factors x K nearest-code search
  masks     masks.sample_masks / masks.training_masks: [batch, T, M] masks
  iql       iql.update (one update per jit call) and iql.make_train (n updates in one scan),
            against the host-sampled, one-jit-call-per-update loop of the reference JAX IQL
            (written here as that structure around our own iql.update) and d3rlpy's IQL
            (PyTorch, CPU; same nets, batch and data; skipped if d3rlpy is not importable)
  proxy     proxy.logits (GRU as a lax.scan over the window), proxy.logits_from_indices (the
            training form, codes precomputed), and scan vs the same network run by a
            Python loop of jitted proxy.step calls (both giving code indices)

Usage:
  python benchmarks/bench_core.py            # full tables (~10 minutes on 2 busy cores)
  python benchmarks/bench_core.py --quick    # tiny shapes, for CI smoke tests
  python benchmarks/bench_core.py --json out.json --blocks iql,proxy
The peers live in the optional extra `bench` (pip install -e '.[bench]').
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # _common beside this file

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from _common import (  # noqa: E402
    block, compile_aot, machine_info, markdown_table, measure, measure_group, measure_peak,
    mlp_flops,
)
from order_jax import atomic, iql, masks, proxy, vq  # noqa: E402

BLOCKS = ("peak", "quantize", "masks", "iql", "proxy")
OBS_DIM, ACT_DIM = 11, 3  # hopper

# Shapes per mode. Full: the project's real sizes (hopper; batch 256 and (256, 256) MLPs for
# IQL; 64 windows x 64 steps for the proxy, as the ORDER authors train it). Quick: tiny, so
# the whole script compiles and runs in seconds for CI.
FULL = dict(
    peak_sizes=(1024, 2048, 4096),
    quantize=[(256, 11, 50), (4096, 11, 50), (4096, 17, 50), (4096, 11, 128)],
    masks=[(64, 64, 11), (1024, 1000, 11)],
    iql_hidden=(256, 256), iql_batch=256, iql_scan=(100, 1000), iql_data=1_000_000,
    ref_chunk=50,
    proxy=[(64, 64), (256, 64)], proxy_codes=50,
    repeats=7, min_time=0.5,
)
QUICK = dict(
    peak_sizes=(256,),
    quantize=[(64, 11, 8)],
    masks=[(8, 16, 11)],
    iql_hidden=(32, 32), iql_batch=32, iql_scan=(5,), iql_data=2_000,
    ref_chunk=5,
    proxy=[(4, 8)], proxy_codes=8,
    repeats=3, min_time=0.02,
)


# The counting formulas, printed with the tables (the functions below implement them).
FORMULAS = {
    "quantize": "3*B*M*K*D (D subtracts, D multiplies, ~D adds per vector-code distance)",
    "masks": "42*(B*T*M + B*M + 2*B) + 2*B*T*M integer+float ops (threefry2x32 ~38 ops per "
             "random word + 4 to compare; both scenarios drawn; see mask_ops)",
    "iql": "matmuls only: 2*Qf + (Vf+Vb) + 2*Vf + (Af+Ab) + 2*(Qf+Qb), X_f = sum 2*B*in*out over "
           "the net's layers, X_b = weight grads (= X_f) + input grads of all but the first "
           "layer; Q: (obs+act, *hidden, 1) x2 nets, V: (obs, *hidden, 1), actor: (obs, *hidden, act)",
    "proxy": "B*T*[M*enc(1, 64, 64, D) + 3*M*K*D + 2*(M*D+A)*E + 2*(E*3H + H*3H) + "
             "head(H, 256, M*K)], enc/head = forward matmul FLOPs of those MLPs; "
             "logits_from_indices: without the first two terms",
}


# ----------------------------------------------------------------------------- results


class Results:
    """Rows of the main table and of the peer table, plus printed notes."""

    def __init__(self, peak_gflops: float | None):
        self.peak = peak_gflops
        self.rows: list[dict] = []
        self.peers: list[dict] = []
        self.notes: list[str] = []

    def add(self, block_name, variant, shape, timing, items_per_call, item_unit,
            flops=None, xla=None, compile_s=None, calls_per_unit=1):
        """`timing` times one unit of `calls_per_unit` calls (a chunk run without blocking in
        between); `items_per_call`, `flops` and `xla` are per call, not per unit."""
        per_call = timing.per_call_s / calls_per_unit
        gflops = None if flops is None else flops / per_call / 1e9
        row = dict(block=block_name, variant=variant, shape=shape, compile_s=compile_s,
                   calls_per_s=1.0 / per_call, items_per_s=items_per_call / per_call,
                   item_unit=item_unit, spread=timing.spread, repeats=timing.repeats,
                   number=timing.number, best_calls_per_s=calls_per_unit / timing.best_s,
                   best_items_per_s=items_per_call * calls_per_unit / timing.best_s,
                   flops_per_call=flops, xla_flops_per_call=xla, gflops=gflops,
                   peak_share=None if gflops is None or not self.peak else gflops / self.peak)
        self.rows.append(row)
        return row

    def set_peak(self, peak_gflops: float | None):
        """(Re)computes every row's share of the peak."""
        self.peak = peak_gflops
        for r in self.rows:
            g = r["gflops"]
            r["peak_share"] = None if g is None or not peak_gflops else g / peak_gflops

    def compare(self, what, ours: dict, peer: dict | None, peer_name: str, note: str = ""):
        self.peers.append(dict(
            comparison=what, ours=ours["variant"], ours_rate=ours["items_per_s"],
            peer=peer_name, peer_rate=None if peer is None else peer["items_per_s"],
            unit=ours["item_unit"],
            ratio=None if peer is None else ours["items_per_s"] / peer["items_per_s"],
            best_ratio=None if peer is None else ours["best_items_per_s"] / peer["best_items_per_s"],
            note=note))

    def note(self, text: str):
        print(f"  note: {text}", flush=True)
        self.notes.append(text)


def _pct(x):
    if x is None:
        return "—"
    return f"{100 * x:.0f}%" if 100 * x >= 10 else f"{100 * x:.2g}%"


def print_tables(res: Results, info: dict):
    print()
    print(f"## bench_core — {info['date_utc']}, {info['cpu']}, {info['cores']} cores, "
          f"jax {info['jax']}, load avg at start {info['loadavg_start'][0]:.2f}, "
          f"at end {info['loadavg_end'][0]:.2f}")
    if res.peak:
        ends = [info[k] for k in ("peak", "peak_end") if k in info]
        print(f"\nMeasured peak (float32 matmul in jax, best of start/end): {res.peak:.1f} GFLOP/s "
              f"(start {ends[0]['gflops']:.1f} at n={ends[0]['size']}"
              + (f", end {ends[1]['gflops']:.1f} at n={ends[1]['size']})" if len(ends) > 1 else ")"))
    if "peak_bf16" in info:
        bf = info["peak_bf16"]
        print(f"Measured peak (bfloat16 matmul, float32 accumulation): {bf['gflops']:.1f} GFLOP/s at "
              f"n={bf['size']} ({bf['gflops'] / res.peak:.2f}x the float32 peak); every block below "
              "runs in float32, so '% peak' is of the float32 peak")
    print()
    headers = ["block", "variant", "shape", "compile s", "calls/s", "items/s", "item",
               "spread", "best items/s", "FLOPs/call", "XLA FLOPs/call", "GFLOP/s", "% peak"]
    rows = [[r["block"], r["variant"], r["shape"],
             "—" if r["compile_s"] is None else f"{r['compile_s']:.2f}",
             r["calls_per_s"], r["items_per_s"], r["item_unit"], _pct(r["spread"]),
             r["best_items_per_s"],
             r["flops_per_call"], r["xla_flops_per_call"], r["gflops"], _pct(r["peak_share"])]
            for r in res.rows]
    print(markdown_table(headers, rows))
    if res.peers:
        print()
        headers = ["comparison", "ours", "ours rate", "peer", "peer rate", "unit",
                   "ours / peer (medians)", "(best repeats)", "note"]
        rows = [[p["comparison"], p["ours"], p["ours_rate"], p["peer"],
                 "skipped" if p["peer_rate"] is None else p["peer_rate"], p["unit"],
                 "—" if p["ratio"] is None else f"{p['ratio']:.2f}x",
                 "—" if p["best_ratio"] is None else f"{p['best_ratio']:.2f}x",
                 p["note"] or ""] for p in res.peers]
        print(markdown_table(headers, rows))
    if res.notes:
        print()
        for n in res.notes:
            print(f"- {n}")
    sys.stdout.flush()


# ----------------------------------------------------------------------------- blocks


def bench_quantize(res: Results, mode: dict):
    """Nearest-code search per factor: z_e [B, M, D] against codebooks [M, K, D]."""
    D = vq.VQConfig().code_dim
    fn = lambda cb, z: vq.quantize_factors({"codebook": cb}, z)
    for B, M, K in mode["quantize"]:
        rng = np.random.default_rng(B * 1000 + M * 10 + K)  # numpy: no compile per input
        z = jnp.asarray(rng.standard_normal((B, M, D), dtype=np.float32))
        cb = jnp.asarray(rng.uniform(-1.0, 1.0, (M, K, D)).astype(np.float32))
        compiled, c_s, xla = compile_aot(fn, cb, z)
        t = measure(lambda: block(compiled(cb, z)), repeats=mode["repeats"], min_time=mode["min_time"])
        # FLOPs: one squared distance per (vector, code): D subtracts, D multiplies, D-1 adds
        # ~ 3D; argmin and the straight-through add are O(B*M*K) / O(B*M*D) compares/adds.
        flops = 3 * B * M * K * D
        res.add("quantize", "vq.quantize_factors", f"B={B} M={M} K={K} D={D}", t, B * M,
                "factor vectors", flops, xla, c_s)


def mask_ops(B: int, T: int, M: int) -> int:
    """Operation count of sample_masks from the shapes (integer + float ops, not FLOPs).

    Random 32-bit words drawn: B*T*M (dynamic) + B*M (reduction; both are drawn, then one is
    selected) + 2*B (splitting the key per trajectory). threefry2x32 makes a pair of words
    in 20 rounds of (add, rotate, xor) plus 5 key injections of 3 adds: 75 ops per pair
    (a rotate is one AVX-512 instruction), ~38 per word; ~4 more turn a word into a float in
    [0, 1) and compare it with eta; the select between scenarios and the cast ~2 per entry.
    """
    words = B * T * M + B * M + 2 * B
    return 42 * words + 2 * B * T * M


def bench_masks(res: Results, mode: dict):
    for B, T, M in mode["masks"]:
        keys = jax.random.split(jax.random.key(0), 64)
        key = keys[0]
        sm = lambda k, s, e: masks.sample_masks(k, s, e, B, T, M)
        compiled, c_s, xla = compile_aot(sm, key, jnp.int32(0), jnp.float32(0.5))
        i = [0]

        def call():
            i[0] += 1
            return block(compiled(keys[i[0] % 64], jnp.int32(0), jnp.float32(0.5)))

        t = measure(call, repeats=mode["repeats"], min_time=mode["min_time"])
        res.add("masks", "masks.sample_masks", f"B={B} T={T} M={M}", t, B * T * M,
                "mask entries", mask_ops(B, T, M), xla, c_s)

        tm = lambda k, step: masks.training_masks(k, step, B, T, M)
        compiled_t, c_s, xla = compile_aot(tm, key, jnp.int32(0))

        def call_t():
            i[0] += 1
            return block(compiled_t(keys[i[0] % 64], jnp.int32(i[0])))

        t = measure(call_t, repeats=mode["repeats"], min_time=mode["min_time"])
        res.add("masks", "masks.training_masks", f"B={B} T={T} M={M}", t, B * T * M,
                "mask entries", mask_ops(B, T, M) + 42 * B, xla, c_s)  # + eta draws


def iql_update_flops(B: int, hidden, obs_dim: int, act_dim: int) -> int:
    """Matmul FLOPs of one iql.update, counted from the layer shapes (see _common.mlp_flops).

    Following the update's own order: target twin Q forward (2 nets) on (s, a); V forward +
    backward; V forward again with the new params on s (the advantage weights); actor forward
    + backward; V forward on s'; twin Q forward + backward. Adam, the Polyak update and the
    elementwise losses are O(parameters) or O(B) and not counted.
    """
    h = tuple(hidden)
    q_f, q_b = mlp_flops(B, (obs_dim + act_dim, *h, 1))
    v_f, v_b = mlp_flops(B, (obs_dim, *h, 1))
    a_f, a_b = mlp_flops(B, (obs_dim, *h, act_dim))
    return 2 * q_f + (v_f + v_b) + v_f + (a_f + a_b) + v_f + 2 * (q_f + q_b)


def synthetic_transitions(n: int, seed: int = 0) -> dict:
    """Hopper-sized transitions with fixed-seed random contents (speed does not depend on
    the values; the same arrays feed every implementation)."""
    rng = np.random.default_rng(seed)
    return dict(
        observations=rng.standard_normal((n, OBS_DIM), dtype=np.float32),
        actions=rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32),
        rewards=rng.standard_normal(n, dtype=np.float32),
        next_observations=rng.standard_normal((n, OBS_DIM), dtype=np.float32),
        dones=(rng.random(n) < 1e-3).astype(np.float32),
    )


def bench_iql(res: Results, mode: dict, torch_threads: tuple[int, ...]):
    """Ours (one update per call; n updates per scanned call) against the reference loop
    structure and d3rlpy, all timed in one interleaved group on the same data."""
    B, hidden = mode["iql_batch"], mode["iql_hidden"]
    cfg = iql.IQLConfig(hidden=hidden, batch_size=B)
    host = synthetic_transitions(mode["iql_data"])
    n_data = host["rewards"].shape[0]
    flops = iql_update_flops(B, hidden, OBS_DIM, ACT_DIM)
    shape = f"B={B} hidden={tuple(hidden)} obs={OBS_DIM} act={ACT_DIM}"
    state0 = jax.jit(lambda k: iql.init(k, cfg, OBS_DIM, ACT_DIM))(jax.random.key(0))
    key = jax.random.key(1)
    calls, meta = {}, {}

    # --- ours, one update per jit call, batch already on device (no sampling).
    idx = np.random.default_rng(1).integers(0, n_data, B)
    dev_batch = iql.Batch(*(jnp.asarray(host[k][idx]) for k in iql.Batch._fields))
    upd = functools.partial(iql.update, cfg)
    compiled, c_s, xla = compile_aot(upd, state0, dev_batch, key)

    def make_one():
        st = [state0]

        def one():
            st[0], m = compiled(st[0], dev_batch, key)
            return block((st[0], m))
        return one

    calls["one"] = make_one()
    meta["one"] = dict(variant="iql.update, 1 per call (device batch)", items=1, flops=flops,
                       xla=xla, compile_s=c_s)

    # --- ours, n updates in one lax.scan, batches sampled on device from the device dataset.
    train = iql.make_train(cfg, {k: jnp.asarray(v) for k, v in host.items()})
    keys = jax.random.split(jax.random.key(2), 16)
    first_call = {}
    for n in mode["iql_scan"]:
        # Called as a user calls it (train is jitted inside, n static, the dataset an
        # argument); its compile time is the first call less one steady call (set below).
        def make_scanned(n=n):
            st = [state0, 0]

            def scanned():
                st[1] += 1
                st[0], m = train(st[0], keys[st[1] % 16], n)
                return block((st[0], m))
            return scanned

        calls[f"scan{n}"] = make_scanned()
        t0 = time.perf_counter()
        calls[f"scan{n}"]()
        first_call[f"scan{n}"] = time.perf_counter() - t0
        meta[f"scan{n}"] = dict(variant=f"iql.make_train, {n} per call (scan)", items=n,
                                flops=n * flops, xla="loop", compile_s=None)

    # --- peer: the reference JAX IQL's loop structure: numpy sampling on the host, then one
    # jitted update per step fed host arrays (transferred at the call); no blocking inside the
    # loop (the reference only syncs when it logs), so we block once per chunk of updates.
    # jax.jit of the same function reuses the update compiled above: no compile time here.
    jit_update = jax.jit(upd)
    rng = np.random.default_rng(3)
    chunk = mode["ref_chunk"]
    st_ref = [state0]

    def ref_chunk():
        s = st_ref[0]
        for _ in range(chunk):
            i = rng.integers(0, n_data, B)
            batch = iql.Batch(*(host[k][i] for k in iql.Batch._fields))
            s, m = jit_update(s, batch, key)
        st_ref[0] = s
        return block((s, m))

    calls["ref"] = ref_chunk
    meta["ref"] = dict(variant="reference structure: host numpy sample + 1 jit call/update",
                       items=1, flops=flops, xla=None, compile_s=None, per_unit=chunk)

    # --- peer: d3rlpy's IQL on PyTorch (CPU), one entry per torch thread count.
    d3_names = add_d3rlpy(res, calls, meta, mode, host, flops, torch_threads)

    timings = measure_group(calls, repeats=mode["repeats"], min_time=mode["min_time"])
    rows = {}
    for name, t in timings.items():
        m = meta[name]
        if name in first_call:
            m["compile_s"] = max(first_call[name] - t.per_call_s, 0.0)
        rows[name] = res.add("iql", m["variant"], shape, t, m["items"], "updates", m["flops"],
                             m["xla"], m["compile_s"], calls_per_unit=m.get("per_unit", 1))
    best_scan = max((rows[f"scan{n}"] for n in mode["iql_scan"]), key=lambda r: r["items_per_s"])
    res.compare("IQL updates/s", best_scan, rows["ref"], "reference JAX IQL loop structure")
    res.compare("IQL updates/s", rows["one"], rows["ref"], "reference JAX IQL loop structure",
                "both one jit call per update; ours without sampling or transfer")
    if d3_names:
        best_d3 = max((rows[n] for n in d3_names), key=lambda r: r["items_per_s"])
        res.compare("IQL updates/s", best_scan, best_d3, f"{best_d3['variant']} (best)")
    else:
        res.compare("IQL updates/s", best_scan, None, "d3rlpy IQL (not installed)")


def add_d3rlpy(res: Results, calls: dict, meta: dict, mode: dict, host: dict, flops: int,
               torch_threads: tuple[int, ...]) -> list[str]:
    """Adds d3rlpy IQL update entries (host-sampled numpy batches) to `calls`; returns their
    names, or [] with a note when d3rlpy / torch cannot be imported."""
    try:
        import torch
        import d3rlpy
        from d3rlpy.algos import IQLConfig as D3IQLConfig
        from d3rlpy.dataset import TransitionMiniBatch
        from d3rlpy.models.encoders import VectorEncoderFactory
    except Exception as e:  # ImportError, or a broken torch install
        res.note(f"d3rlpy peer skipped: cannot import d3rlpy/torch ({type(e).__name__}: {e}); "
                 "install the peers with pip install -e '.[bench]'")
        return []

    B, hidden = mode["iql_batch"], list(mode["iql_hidden"])
    enc = VectorEncoderFactory(hidden_units=hidden)
    # Same hyperparameters as iql.IQLConfig's defaults: expectile 0.7, beta 3, gamma 0.99,
    # tau 0.005, Adam 3e-4, twin Q, exp-advantage clipped at 100, same hidden widths for the
    # actor (Gaussian, state-independent log-std in [-5, 2]), the twin Q and V.
    torch.manual_seed(0)
    algo = D3IQLConfig(batch_size=B, actor_encoder_factory=enc, critic_encoder_factory=enc,
                       value_encoder_factory=enc, expectile=0.7, weight_temp=3.0, gamma=0.99,
                       tau=0.005, n_critics=2, max_weight=100.0, actor_learning_rate=3e-4,
                       critic_learning_rate=3e-4).create(device="cpu:0")
    algo.create_impl((OBS_DIM,), ACT_DIM)
    n_data = host["rewards"].shape[0]
    rng = np.random.default_rng(4)
    ones = np.ones((B, 1), np.float32)

    def step():
        i = rng.integers(0, n_data, B)
        batch = TransitionMiniBatch(
            observations=host["observations"][i], actions=host["actions"][i],
            rewards=host["rewards"][i, None], next_observations=host["next_observations"][i],
            next_actions=host["actions"][i], terminals=host["dones"][i, None], intervals=ones,
            transitions=[])
        return algo.update(batch)  # synchronous on the CPU; returns python floats

    names = []
    for n_threads in torch_threads:
        name = f"d3rlpy{n_threads}"
        calls[name] = (functools.partial(torch.set_num_threads, n_threads), step)
        meta[name] = dict(variant=f"d3rlpy {d3rlpy.__version__} IQL, torch {torch.__version__}, "
                                  f"{n_threads} thread(s)", items=1, flops=flops, xla=None,
                          compile_s=None)
        names.append(name)
    return names


def proxy_step_flops(M: int, K: int, D: int, A: int, pcfg: proxy.ProxyConfig,
                     vcfg: vq.VQConfig) -> int:
    """Matmul/distance FLOPs of one proxy step for one trajectory, from the shapes.

    Frozen Φ encoder per factor (1 -> enc_hidden -> D) and nearest code (3*K*D per factor);
    input MLP (M*D + A -> embed); flax GRUCell: three gates each with an input and a hidden
    dense layer, 2*(E*3H + H*3H); head (H -> head -> M*K). Gathers, the mask-token select,
    gate nonlinearities and biases are not counted.
    """
    enc = mlp_flops(1, (1, *vcfg.enc_hidden, D))[0] * M
    quant = 3 * M * K * D
    emb = mlp_flops(1, (M * D + A, *pcfg.embed))[0]
    E, H = pcfg.embed[-1], pcfg.hidden
    gru = 2 * (E * 3 * H + H * 3 * H)
    head = mlp_flops(1, (H, *pcfg.head, M * K))[0]
    return enc + quant + emb + gru + head


def bench_proxy(res: Results, mode: dict):
    """The scanned proxy encoder (training form: logits over windows) and, for the peer
    ratio, scan vs a Python loop of jitted steps, both producing the code indices."""
    M, A, K = OBS_DIM, ACT_DIM, mode["proxy_codes"]
    vcfg = vq.VQConfig(num_codes=K)
    D = vcfg.code_dim
    pcfg = proxy.ProxyConfig()
    vq_params = jax.jit(lambda k: vq.init(k, vcfg, M))(jax.random.key(10))
    params = jax.jit(lambda k: proxy.init(k, pcfg, M, K, D, A))(jax.random.key(11))
    per_step = proxy_step_flops(M, K, D, A, pcfg, vcfg)
    # without the frozen encoder and the nearest-code search (first two terms of the formula)
    per_step_from_idx = per_step - M * mlp_flops(1, (1, *vcfg.enc_hidden, D))[0] - 3 * M * K * D
    step = jax.jit(lambda p, vp, c, o, m, a: proxy.step(p, pcfg, vp, vcfg, c, o, m, a))
    for B, T in mode["proxy"]:
        # Inputs made with numpy (no compile per input): standard-normal observations, the
        # dynamic-missing scenario at eta = 0.5 (Bernoulli per step and factor), actions in [-1, 1].
        rng = np.random.default_rng(B * 100 + T)
        obs_np = rng.standard_normal((B, T, M), dtype=np.float32)
        mask_np = (rng.random((B, T, M)) >= 0.5).astype(np.float32)
        a_np = rng.uniform(-1.0, 1.0, (B, T, A)).astype(np.float32)
        obs, mask, prev_a = jnp.asarray(obs_np), jnp.asarray(mask_np), jnp.asarray(a_np)
        shape = f"B={B} T={T} M={M} K={K} H={pcfg.hidden}"
        flops = B * T * per_step
        args = (params, vq_params, obs, mask, prev_a)

        lg = lambda p, vp, o, m, a: proxy.logits(p, pcfg, vp, vcfg, o, m, a)
        compiled_l, c_l, _ = compile_aot(lg, *args)

        # Same network, same outputs (code indices per step) both ways, for the peer ratio.
        def scanned_idx(p, vp, o, m, a):
            true = proxy.true_indices(vp, vcfg, o, m)
            return proxy.predict_indices(proxy.logits(p, pcfg, vp, vcfg, o, m, a), true, m)

        compiled_i, c_i, _ = compile_aot(scanned_idx, *args)

        # The training form: codes of the full states precomputed once per dataset, so the
        # frozen encoder and the nearest-code search leave the per-window work.
        idx_np = np.asarray(jax.jit(lambda vp, o: vq.encode_indices(vp, vcfg, o))(vq_params, obs))
        idx_args = (params, vq_params, jnp.asarray(idx_np), mask, prev_a)
        lgi = lambda p, vp, i, m, a: proxy.logits_from_indices(p, pcfg, vp, i, m, a)
        compiled_fi, c_fi, _ = compile_aot(lgi, *idx_args)

        # Per-step inputs sliced once, outside the timed loop, and already on the device.
        obs_steps = [jnp.asarray(obs_np[:, i]) for i in range(T)]
        mask_steps = [jnp.asarray(mask_np[:, i]) for i in range(T)]
        a_steps = [jnp.asarray(a_np[:, i]) for i in range(T)]
        carry0 = jnp.asarray(np.zeros(proxy.init_carry(pcfg, B).shape, np.float32))

        def loop():
            carry, out = carry0, []
            for i in range(T):
                idx, carry = step(params, vq_params, carry, obs_steps[i], mask_steps[i], a_steps[i])
                out.append(idx)
            return block(out)  # block once per window: the loop's steps chain through carry

        t0 = time.perf_counter()
        loop_idx = loop()
        first = time.perf_counter() - t0
        # XLA's count of one step (a loop-free program) x T steps: checks the formula.
        step_fn = lambda p, vp, c, o, m, a: proxy.step(p, pcfg, vp, vcfg, c, o, m, a)
        _, _, xla_step = compile_aot(step_fn, params, vq_params, carry0, obs_steps[0],
                                     mask_steps[0], a_steps[0])
        xla_loop = None if xla_step is None else T * xla_step
        timings = measure_group({"logits": lambda: block(compiled_l(*args)),
                                 "from_idx": lambda: block(compiled_fi(*idx_args)),
                                 "idx": lambda: block(compiled_i(*args)),
                                 "loop": loop},
                                repeats=mode["repeats"], min_time=mode["min_time"])
        res.add("proxy", "proxy.logits (GRU lax.scan over T)", shape, timings["logits"], B * T,
                "window steps", flops, "loop", c_l)
        res.add("proxy", "proxy.logits_from_indices (codes precomputed)", shape,
                timings["from_idx"], B * T, "window steps", B * T * per_step_from_idx, "loop", c_fi)
        ours = res.add("proxy", "scan -> code indices", shape, timings["idx"], B * T,
                       "window steps", flops, "loop", c_i)
        peer = res.add("proxy", "peer: Python loop of jitted proxy.step", shape, timings["loop"],
                       B * T, "window steps", flops, xla_loop, first)
        agree = float(np.mean(np.asarray(compiled_i(*args))
                              == np.stack([np.asarray(x) for x in loop_idx], axis=1)))
        res.compare(f"proxy encoder, {B} windows x {T} steps", ours, peer,
                    "Python loop of jitted proxy.step", f"same code indices: {100 * agree:.2f}%")


# ----------------------------------------------------------------------------- main


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny shapes and few repeats (CI smoke test)")
    p.add_argument("--blocks", default=",".join(BLOCKS),
                   help=f"comma-separated subset of {','.join(BLOCKS)} (default: all)")
    p.add_argument("--repeats", type=int, default=None, help="timed repeats per row (median taken)")
    p.add_argument("--min-time", type=float, default=None, help="seconds per timed repeat")
    p.add_argument("--torch-threads", default="1,2",
                   help="torch thread counts to time d3rlpy with (default 1,2; best one is compared)")
    p.add_argument("--json", default=None, help="also write all rows to this JSON file (atomically)")
    args = p.parse_args(argv)
    blocks = tuple(b.strip() for b in args.blocks.split(",") if b.strip())
    bad = [b for b in blocks if b not in BLOCKS]
    if bad:
        p.error(f"--blocks: unknown block(s) {bad}; expected a subset of {list(BLOCKS)}")
    try:
        threads = tuple(int(x) for x in args.torch_threads.split(",") if x.strip())
    except ValueError:
        p.error(f"--torch-threads: expected comma-separated integers, got {args.torch_threads!r}")
    if not threads or min(threads) < 1:
        p.error(f"--torch-threads: expected positive integers, got {args.torch_threads!r}")
    if args.repeats is not None and args.repeats < 1:
        p.error(f"--repeats: expected >= 1, got {args.repeats}")
    if args.min_time is not None and not args.min_time > 0:
        p.error(f"--min-time: expected > 0, got {args.min_time}")
    return args, blocks, threads


def main(argv=None) -> Results:
    args, blocks, threads = parse_args(argv)
    mode = dict(QUICK if args.quick else FULL)
    if args.repeats is not None:
        mode["repeats"] = args.repeats
    if args.min_time is not None:
        mode["min_time"] = args.min_time
    info = machine_info()
    info["mode"] = "quick" if args.quick else "full"
    info["command"] = " ".join([os.path.basename(sys.executable), *sys.argv])
    print(f"bench_core ({info['mode']}): {info['cpu']}, {info['cores']} cores, jax {info['jax']}, "
          f"load avg {info['loadavg_start'][0]:.2f}", flush=True)

    peak = None
    if "peak" in blocks:
        print("[peak] float32 matmul ...", flush=True)
        info["peak"] = measure_peak(mode["peak_sizes"], repeats=mode["repeats"],
                                    min_time=mode["min_time"])
        peak = info["peak"]["gflops"]
    res = Results(peak)
    for name, fn in (("quantize", lambda: bench_quantize(res, mode)),
                     ("masks", lambda: bench_masks(res, mode)),
                     ("iql", lambda: bench_iql(res, mode, threads)),
                     ("proxy", lambda: bench_proxy(res, mode))):
        if name in blocks:
            print(f"[{name}] ...", flush=True)
            t0 = time.perf_counter()
            fn()
            print(f"[{name}] done in {time.perf_counter() - t0:.1f} s", flush=True)
    if "peak" in blocks:
        # Measured again at the end: the peak is the better of the two (a shared machine
        # is slower at times; the peak is what it can do), both are printed.
        print("[peak] float32 matmul again ...", flush=True)
        info["peak_end"] = measure_peak(mode["peak_sizes"], repeats=mode["repeats"],
                                        min_time=mode["min_time"])
        res.set_peak(max(info["peak"]["gflops"], info["peak_end"]["gflops"]))
        # The bfloat16 peak, for reference: a block in bf16 would be held against it; every
        # block here runs in float32, so the shares above are of the float32 peak.
        print("[peak] bfloat16 matmul (float32 accumulation) ...", flush=True)
        info["peak_bf16"] = measure_peak(mode["peak_sizes"], repeats=mode["repeats"],
                                         min_time=mode["min_time"], dtype=jnp.bfloat16)
    for name, formula in FORMULAS.items():
        if name in blocks:
            res.notes.append(f"FLOPs/call, {name}: {formula}")
    res.notes.append("XLA FLOPs/call = XLA's cost analysis of the compiled program (counts every "
                     "elementwise op; 'loop' where the program holds a lax.scan, whose body XLA "
                     "counts once); for the step loop it is T x one step's count")
    res.notes.append("rates are medians over the repeats; 'best items/s' is the fastest repeat, "
                     "the better estimate of the unloaded speed when the machine is shared")
    res.notes.append("spread = (slowest - fastest repeat) / median; compile s = trace + lower + "
                     "compile (AOT), or for iql.make_train the first call less one steady call, "
                     "or for the proxy step loop the first window (compile included)")
    info["loadavg_end"] = os.getloadavg()
    print_tables(res, info)
    if args.json:
        atomic.write_json(args.json, {"info": info, "rows": res.rows, "peers": res.peers,
                                      "notes": res.notes}, default=float)
    return res


if __name__ == "__main__":
    main()
