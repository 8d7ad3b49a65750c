"""Speed-ups proposed for the training updates, measured on the gradients train.py computes:
the proxy's loss gradient in four forms and the twin critics' in two, timed interleaved.

    python benchmarks/training_levers.py --out docs/results/training_levers.json
    python benchmarks/training_levers.py --quick          # smoke test: tiny shapes, few repeats

Forms (each the same function of the same parameters; the benchmark reports how far their
gradients are from the project's, bitwise and relative):

  proxy, `today`       proxy.run_from_indices as the stream update differentiates it: the input
                       MLP over all T steps at once, flax's GRUCell in a lax.scan, the head over
                       all T steps at once, then proxy.masked_cross_entropy;
  proxy, `step_scan`   one lax.scan whose body is the whole step (inputs, embedding, GRU, head):
                       forward-only (proxy.logits with the encoder inside) this form measured
                       1.5-2.1x faster than proxy.logits;
  proxy, `fused_gates` the GRU's three input kernels applied to all T steps as one matmul before
                       the scan, its three recurrent kernels as one matmul per step (cuDNN's
                       layout), flax's parameters unchanged;
  proxy, `bf16`        `fused_gates` with every matmul (input MLP, GRU, head) on bfloat16
                       inputs and float32 accumulation (`preferred_element_type`);
  proxy, `unroll_8`    `today` with the GRU's scan unrolled 8 steps per loop iteration
                       (`ProxyConfig.unroll = 8`): fewer loop iterations, a larger body;
  critic, `today`      nets.TwinQ: two MLPs on the same (s, a);
  critic, `stacked`    the two critics' parameters stacked and one vmapped MLP (batched matmuls);
  critic, `bf16`       the two MLPs with bfloat16 matmul inputs, float32 accumulation.

Each proxy form is also timed forward only (the logits), so the forward and training ratios can
be told apart. Shapes: the paper and quick presets' proxy (batch x window from
config.preset(...).proxy, hopper's M = 11, K and D from the VQ config) and the IQL head's
batch and widths on ORDER's input (M*D) and the raw state (M).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from order_jax import atomic, config, proxy  # noqa: E402
from order_jax.nets import MLP, TwinQ  # noqa: E402
from order_jax.revision import command_line, git_revision  # noqa: E402

from _common import block, machine_info, markdown_table, measure_group  # noqa: E402

M, A = 11, 3   # hopper's factors and actions


def f32_matmul(x, w):
    return x @ w


def bf16_matmul(x, w):
    """x @ w on bfloat16 inputs, accumulated in float32."""
    return jnp.matmul(x.astype(jnp.bfloat16), w.astype(jnp.bfloat16), preferred_element_type=jnp.float32)


def mlp_apply(params, x, activate_final: bool = False, matmul=f32_matmul):
    """nets.MLP's forward pass (ReLU between layers) with the matmul given."""
    names = sorted(params["params"], key=lambda n: int(n.split("_")[1]))
    for i, n in enumerate(names):
        x = matmul(x, params["params"][n]["kernel"]) + params["params"][n]["bias"]
        if i < len(names) - 1 or activate_final:
            x = jax.nn.relu(x)
    return x


def fused_gru_scan(gru_params, h0, x, resets, matmul=f32_matmul):
    """flax GRUCell's recurrence over x [B, T, F] with its six kernels fused into two matmuls:
    the input projections of all T steps before the scan, the recurrent ones per step."""
    g = gru_params["params"]
    wi = jnp.concatenate([g["ir"]["kernel"], g["iz"]["kernel"], g["in"]["kernel"]], axis=1)
    bi = jnp.concatenate([g["ir"]["bias"], g["iz"]["bias"], g["in"]["bias"]])
    wh = jnp.concatenate([g["hr"]["kernel"], g["hz"]["kernel"], g["hn"]["kernel"]], axis=1)
    H = h0.shape[-1]
    xi = matmul(x, wi) + bi

    def step(h, inp):
        xt, r_ = inp
        h = jnp.where(r_[:, None] > 0, jnp.zeros_like(h), h)
        hh = matmul(h, wh)
        r = jax.nn.sigmoid(xt[:, :H] + hh[:, :H])
        z = jax.nn.sigmoid(xt[:, H:2 * H] + hh[:, H:2 * H])
        n = jnp.tanh(xt[:, 2 * H:] + r * (hh[:, 2 * H:] + g["hn"]["bias"]))
        h = (1.0 - z) * n + z * h
        return h, h

    carry, ys = jax.lax.scan(step, h0, (jnp.swapaxes(xi, 0, 1), jnp.swapaxes(resets, 0, 1)))
    return carry, jnp.swapaxes(ys, 0, 1)


def proxy_forms(pc: proxy.ProxyConfig, vq_params):
    """{form: run(params, idx, mask, prev_actions, resets, h0) -> (carry, logits [B, T, M, K])}."""
    K = vq_params["codebook"].shape[1]
    nets = proxy.Nets(pc, M, K)

    def today(params, idx, mask, pa, resets, h0):
        return proxy.run_from_indices(params, pc, vq_params, idx, mask, pa, resets, h0)

    def step_scan(params, idx, mask, pa, resets, h0):
        def step(h, inp):
            i, m, a, r = inp
            x = nets.embed.apply(params["embed"], proxy.inputs_from_indices(params, pc, vq_params, i, m, a))
            h = jnp.where(r[:, None] > 0, jnp.zeros_like(h), h)
            h, y = nets.gru.apply(params["gru"], h, x)
            return h, proxy.head_logits(nets, params, y)
        sw = lambda v: jnp.swapaxes(v, 0, 1)  # noqa: E731
        carry, lg = jax.lax.scan(step, h0, (sw(idx), sw(mask), sw(pa), sw(resets)))
        return carry, sw(lg)

    def fused_gates(params, idx, mask, pa, resets, h0):
        x = nets.embed.apply(params["embed"], proxy.inputs_from_indices(params, pc, vq_params, idx, mask, pa))
        carry, hs = fused_gru_scan(params["gru"], h0, x, resets)
        return carry, proxy.head_logits(nets, params, hs)

    def bf16(params, idx, mask, pa, resets, h0):
        x = mlp_apply(params["embed"], proxy.inputs_from_indices(params, pc, vq_params, idx, mask, pa),
                      activate_final=True, matmul=bf16_matmul)
        carry, hs = fused_gru_scan(params["gru"], h0, x, resets, matmul=bf16_matmul)
        out = mlp_apply(params["head"], hs, matmul=bf16_matmul)
        return carry, out.reshape(*out.shape[:-1], M, K)

    unrolled = dataclasses.replace(pc, unroll=8)

    def unroll_8(params, idx, mask, pa, resets, h0):
        return proxy.run_from_indices(params, unrolled, vq_params, idx, mask, pa, resets, h0)

    return {"today": today, "step_scan": step_scan, "fused_gates": fused_gates, "bf16": bf16,
            "unroll_8": unroll_8}


def stacked_twin_q(hidden):
    """apply(params, s, a) -> (q1, q2) for nets.TwinQ's parameters, both critics in one vmap."""
    mlp = MLP((*hidden, 1))

    def apply(params, s, a):
        sa = jnp.concatenate([s, a], axis=-1)
        st = jax.tree.map(lambda u, v: jnp.stack([u, v]), params["params"]["q1"], params["params"]["q2"])
        q = jax.vmap(lambda p: mlp.apply({"params": p}, sa)[..., 0])(st)
        return q[0], q[1]
    return apply


def bf16_twin_q(params, s, a):
    """nets.TwinQ's (q1, q2) with bfloat16 matmul inputs, float32 accumulation."""
    sa = jnp.concatenate([s, a], axis=-1)
    return tuple(mlp_apply({"params": params["params"][n]}, sa, matmul=bf16_matmul)[..., 0] for n in ("q1", "q2"))


def _gap(ref, other) -> dict:
    """Bitwise equality and the largest |difference| relative to the largest |reference| entry."""
    la, lb = jax.tree.leaves(ref), jax.tree.leaves(other)
    scale = max(float(jnp.max(jnp.abs(u))) for u in la) or 1.0
    diff = max(float(jnp.max(jnp.abs(u - v))) for u, v in zip(la, lb))
    return {"bitwise_equal": all(bool(jnp.array_equal(u, v)) for u, v in zip(la, lb)),
            "max_rel_diff": diff / scale}


def _rows(group: str, preset: str, shape: str, fns: dict, args: tuple, repeats: int, min_time: float):
    outs = {n: block(f(*args)) for n, f in fns.items()}
    times = measure_group({n: (lambda f=f: block(f(*args))) for n, f in fns.items()},
                          repeats=repeats, min_time=min_time)
    base = times["today"]
    rows = []
    for n, t in times.items():
        rows.append({"group": group, "preset": preset, "shape": shape, "form": n,
                     "ms_median": 1e3 * t.per_call_s, "ms_best": 1e3 * t.best_s, "spread": t.spread,
                     "speedup_median": base.per_call_s / t.per_call_s, "speedup_best": base.best_s / t.best_s,
                     **_gap(outs["today"], outs[n])})
    return rows


def proxy_rows(preset: str, pc: proxy.ProxyConfig, vc, repeats: int, min_time: float) -> list[dict]:
    from order_jax import vq

    B, T = pc.batch_size, pc.window
    k = jax.random.PRNGKey(0)
    vq_params = vq.init(k, vc, M)
    params = proxy.init(jax.random.PRNGKey(1), pc, M, vc.num_codes, vc.code_dim, A)
    ks = jax.random.split(jax.random.PRNGKey(2), 4)
    idx = jax.random.randint(ks[0], (B, T, M), 0, vc.num_codes)
    mask = (jax.random.uniform(ks[1], (B, T, M)) > 0.5).astype(jnp.float32)
    pa = jax.random.normal(ks[2], (B, T, A))
    resets = (jax.random.uniform(ks[3], (B, T)) > 0.98).astype(jnp.float32)   # some episode starts
    h0, valid = jnp.zeros((B, pc.hidden)), jnp.ones((B, T))
    forms = proxy_forms(pc, vq_params)

    def grad_of(run):
        def loss(p):
            carry, lg = run(p, idx, mask, pa, resets, h0)
            return proxy.masked_cross_entropy(lg, idx, mask, valid)[0], carry
        return jax.jit(lambda p: jax.grad(loss, has_aux=True)(p)[0])

    shape = f"{B} x {T} steps, M = {M}, K = {vc.num_codes}, GRU {pc.hidden}"
    rows = _rows("proxy gradient", preset, shape, {n: grad_of(f) for n, f in forms.items()}, (params,),
                 repeats, min_time)
    rows += _rows("proxy logits (forward)", preset, shape,
                  {n: jax.jit(lambda p, f=f: f(p, idx, mask, pa, resets, h0)[1]) for n, f in forms.items()},
                  (params,), repeats, min_time)
    return rows


def critic_rows(preset: str, hc, in_dim: int, label: str, repeats: int, min_time: float) -> list[dict]:
    B = hc.batch_size
    ks = jax.random.split(jax.random.PRNGKey(3), 3)
    s, a, y = (jax.random.normal(ks[0], (B, in_dim)), jax.random.normal(ks[1], (B, A)),
               jax.random.normal(ks[2], (B,)))
    net = TwinQ(tuple(hc.hidden))
    params = net.init(jax.random.PRNGKey(4), s, a)

    def grad_of(apply):
        def loss(p):
            q1, q2 = apply(p, s, a)
            return jnp.mean((q1 - y) ** 2 + (q2 - y) ** 2)
        return jax.jit(jax.grad(loss))

    shape = f"batch {B}, widths {tuple(hc.hidden)}, input {label} ({in_dim}) + {A}"
    return _rows("twin-critic gradient", preset, shape,
                 {"today": grad_of(net.apply), "stacked": grad_of(stacked_twin_q(tuple(hc.hidden))),
                  "bf16": grad_of(bf16_twin_q)},
                 (params,), repeats, min_time)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="smoke test: the tiny preset's shapes, 1 repeat")
    p.add_argument("--repeats", type=int, default=7, help="interleaved timed repeats per form (default 7)")
    p.add_argument("--out", default=None, help="JSON output (default: print only)")
    a = p.parse_args(argv)
    if a.repeats < 1:
        p.error("--repeats must be >= 1")
    info = machine_info()
    presets = ["tiny"] if a.quick else ["paper", "quick"]
    repeats, min_time = (1, 0.01) if a.quick else (a.repeats, 0.5)
    rows = []
    for name in presets:
        cfg = config.preset(name)
        rows += proxy_rows(name, cfg.proxy, cfg.vq, repeats, min_time)
        rows += critic_rows(name, cfg.head, M * cfg.vq.code_dim, "z", repeats, min_time)
        rows += critic_rows(name, cfg.raw, M, "raw state", repeats, min_time)
    print(f"\n# {info['cpu']} ({info['cores']} cores), jax {info['jax']}, load at start "
          f"{info['loadavg_start'][0]:.1f}\n")
    print(markdown_table(["what", "preset", "shape", "form", "ms median (best)", "speed-up median (best)",
                          "same bits", "max rel. diff"],
                         [[r["group"], r["preset"], r["shape"], r["form"], f"{r['ms_median']:.2f} ({r['ms_best']:.2f})",
                           f"{r['speedup_median']:.2f} ({r['speedup_best']:.2f})", "yes" if r["bitwise_equal"] else "no",
                           f"{r['max_rel_diff']:.1e}"] for r in rows]))
    if a.out:
        import os
        atomic.write_json(a.out, {"command": command_line("python benchmarks/training_levers.py", argv or sys.argv[1:]),
                                  "revision": git_revision(), "machine": info, "loadavg_end": os.getloadavg(),
                                  "repeats": repeats, "rows": rows}, default=float)
    return 0


if __name__ == "__main__":
    sys.exit(main())
