"""Phase 3: the proxy state encoder Φ̃ of ORDER (paper Eq. (4)–(6)).

At step t each observed factor i enters as its frozen code e^i = Φ^i(s_t^i); each masked
factor enters as one learnable mask token (init N(0, 0.02)). The per-step input is the
concatenation over factors plus the previous action a_{t−1}; a GRU runs over the trajectory
(`lax.scan`), and one categorical head per factor gives K logits. The loss is cross-entropy
on masked factors only (Eq. (6)), averaged over the masked (factor, step) pairs.

Training sequences (`ProxyConfig.sequences`): "episode" (the default) trains on histories
from the episode start (Eq. (6) conditions on τ_{0:t}): each of the batch's rows walks through
one episode from its first step, `window` steps per update, and the GRU carry at the end of a
window is stored in the train state (`ProxyState.stream`) and starts the row's next window,
so the carry at every trained step is the one the policy has at that step of the episode, up
to the parameter updates made since the episode's start (R2D2's "stored state"; ≤ 1000 /
`window` updates). A row that passes its episode's end starts a uniformly drawn episode with
a zero carry, a new η ~ U(eta_range) and a new scenario (dynamic or reduction, p = 1/2), and
keeps both for the whole episode (a reduction mask stays fixed across its windows). This
costs what mid-episode windows cost, where a burn-in from the episode start (or whole-episode
sequences) needs a scan of up to 1000 sequential steps per update.
"windows" (the earlier default) draws windows of `window` steps starting at any row,
mid-episode, from a zero carry, with the scenario alternating between updates.

Prediction keeps the true code of observed factors; a masked factor's code is sampled from
the head's categorical ω^i (Eq. (5); `ProxyConfig.execution="sample"`, the default, keyed by
the policy's per-row key) or taken as its argmax ("argmax"). So with nothing masked
Φ̃(τ) = Φ(s) exactly either way. `step` is the single-step form (carry in, carry out) used
when acting in an environment; `represent` is what the deployed policy calls.

Noise-aware variant (`ProxyConfig.corruption="train"`, past the paper, not the default): a
share of the training episodes (`corruption_share`) also get one of the reading corruptions
of order_jax.corruptions (kind uniform over the five, strength ~ U(corruption_range), drawn
per episode, on the scale of the VQ's per-factor std), applied on top of the masks; the
observed factors enter as the codes of the corrupted readings, the cross-entropy covers every
factor (the target is still each factor's clean code), and at execution every factor's code
comes from its head, since any reading might be wrong. Episode sequences only. With
`corruption_gate` g > 0 (execution only, no retraining) an observed factor keeps its reading's
code unless its head puts probability >= g on one code, and then takes that code (the argmax),
so the head overrides a reading only when it is confident; masked factors follow `execution`
as always; g = 0 is "every code from the head", g above 1 never overrides.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from order_jax import corruptions as corruptions_lib
from order_jax import masks as masks_lib
from order_jax import training, vq
from order_jax.choices import check_choice
from order_jax.data import dataset as ds
from order_jax.nets import MLP, gru_scan

SEQUENCES = ("episode", "windows")
EXECUTIONS = ("sample", "argmax")
CORRUPTIONS = ("none", "train")


@dataclass(frozen=True)
class ProxyConfig:
    hidden: int = 128               # GRU width (authors' code: 128)
    embed: Sequence[int] = (128,)   # per-step input MLP before the GRU
    head: Sequence[int] = (256,)    # MLP head to M×K logits (authors' code: [256])
    lr: float = 1e-3
    batch_size: int = 64            # sequences per batch
    window: int = 64                # steps per sequence and update ("episode": a row's
                                    # consecutive windows make up its episode)
    steps: int = 20_000
    eta_range: tuple = (0.1, 0.9)
    # Read the observed factors' codes standardised per factor (vq.standardized_codes), not
    # as raw code vectors: on the paper preset's drifted codebook this lowered the masked CE
    # after 3000 updates from 2.54 to 2.32.
    standardize_codes: bool = False
    # Where training sequences start: "episode" = at an episode's first step (zero carry, the
    # policy's own carry at every trained step); "windows" = at any row (mid-episode windows
    # from a zero carry, the earlier default).
    sequences: str = "episode"
    # A masked factor's code at execution: "sample" from ω^i (Eq. (5)) or its "argmax".
    execution: str = "sample"
    # "train": the noise-aware variant (module docstring); "none": the paper's proxy.
    corruption: str = "none"
    corruption_share: float = 0.5        # share of training episodes with a corruption
    corruption_range: tuple = (0.0, 1.0)  # their strength s ~ U(range)
    # Execution of the noise-aware proxy: an observed factor's code comes from its head only
    # where the head's top probability is >= this (0: always, the variant as trained).
    corruption_gate: float = 0.0
    # GRU steps per loop iteration of the training scan (lax.scan's unroll): speed only, the
    # same function. On the 2-core CPU unrolling made the paper preset's gradient slower
    # (docs/BENCHMARKS.md); the FLOP count of benchmarks/profile_phases.py unrolls it whole,
    # since XLA's cost analysis counts a loop's body once.
    unroll: int = 1

    def __post_init__(self):
        check_choice("ProxyConfig", "sequences", self.sequences, SEQUENCES)
        check_choice("ProxyConfig", "execution", self.execution, EXECUTIONS)
        check_choice("ProxyConfig", "corruption", self.corruption, CORRUPTIONS)
        if self.corruption == "train" and self.sequences != "episode":
            raise ValueError("ProxyConfig.corruption: 'train' needs sequences='episode' (the "
                             f"corruptions read the episode from its start), got {self.sequences!r}")
        if not (isinstance(self.unroll, int) and self.unroll >= 1):
            raise ValueError(f"ProxyConfig.unroll: expected an integer >= 1, got {self.unroll!r}")
        if not 0.0 <= float(self.corruption_share) <= 1.0:
            raise ValueError(f"ProxyConfig.corruption_share: expected a share in [0, 1], got "
                             f"{self.corruption_share!r}")
        gate = self.corruption_gate
        if isinstance(gate, bool) or not isinstance(gate, (int, float)) or not gate >= 0.0:
            raise ValueError(f"ProxyConfig.corruption_gate: expected a number >= 0, got {gate!r}")
        if gate > 0.0 and self.corruption != "train":
            raise ValueError("ProxyConfig.corruption_gate: gates the noise-aware proxy's "
                             f"execution, needs corruption='train', got {self.corruption!r}")
        lo, hi = (float(v) for v in self.corruption_range)
        if not 0.0 <= lo <= hi <= 1.0:
            raise ValueError("ProxyConfig.corruption_range: expected 0 <= lo <= hi <= 1, got "
                             f"{self.corruption_range!r}")


class Nets:
    """The proxy's three Flax modules, built from the config and the data sizes."""

    def __init__(self, cfg: ProxyConfig, num_factors: int, num_codes: int):
        self.embed = MLP((*cfg.embed,), activate_final=True)
        self.gru = nn.GRUCell(features=cfg.hidden)
        self.head = MLP((*cfg.head, num_factors * num_codes))
        self.num_factors, self.num_codes = num_factors, num_codes


def _sizes(vq_params):
    """(M, K) from the frozen codebook [M, K, D]."""
    m, k, _ = vq_params["codebook"].shape
    return m, k


def init(key, cfg: ProxyConfig, num_factors: int, num_codes: int, code_dim: int, act_dim: int):
    nets = Nets(cfg, num_factors, num_codes)
    k_tok, k_emb, k_gru, k_head = jax.random.split(key, 4)
    in_dim = num_factors * code_dim + act_dim
    emb_params = nets.embed.init(k_emb, jnp.zeros((1, in_dim)))
    e = cfg.embed[-1]
    gru_params = nets.gru.init(k_gru, jnp.zeros((1, cfg.hidden)), jnp.zeros((1, e)))
    head_params = nets.head.init(k_head, jnp.zeros((1, cfg.hidden)))
    return {
        "mask_token": 0.02 * jax.random.normal(k_tok, (code_dim,)),
        "embed": emb_params, "gru": gru_params, "head": head_params,
    }


def true_indices(vq_params, vq_cfg: vq.VQConfig, obs, mask):
    """Frozen Φ codes of obs [..., M]; masked slots are zeroed first so NaN cannot leak."""
    clean = masks_lib.fill_zeros(obs, mask)
    return jax.lax.stop_gradient(vq.encode_indices(vq_params, vq_cfg, clean))


def inputs_from_indices(params, cfg: ProxyConfig, vq_params, idx, mask, prev_action):
    """x_t from code indices idx [..., M]: observed factors' codes, the mask token for
    masked ones, then a_{t−1}. Only observed entries of idx are read."""
    read = vq.standardized_codes if cfg.standardize_codes else vq.lookup
    codes = jax.lax.stop_gradient(read(vq_params, idx))
    tokens = jnp.where(mask[..., None] > 0, codes, params["mask_token"])
    return jnp.concatenate([vq.flatten(tokens), prev_action], axis=-1)


def step_inputs(params, cfg: ProxyConfig, vq_params, vq_cfg, obs, mask, prev_action):
    """x_t from (masked) observations: codes of observed factors, mask token, a_{t−1}."""
    idx = true_indices(vq_params, vq_cfg, obs, mask)
    return inputs_from_indices(params, cfg, vq_params, idx, mask, prev_action)


def head_logits(nets: Nets, params, h):
    """The head's output for GRU outputs h [..., hidden], as logits [..., M, K]."""
    out = nets.head.apply(params["head"], h)
    return out.reshape(*out.shape[:-1], nets.num_factors, nets.num_codes)


def run_from_indices(params, cfg: ProxyConfig, vq_params, idx, mask, prev_actions, resets=None, h0=None):
    """(final carry [B, H], logits [B, T, M, K]) from code indices idx [B, T, M], starting
    from carry h0 [B, H] (zeros by default)."""
    nets = Nets(cfg, *_sizes(vq_params))
    x = nets.embed.apply(params["embed"], inputs_from_indices(params, cfg, vq_params, idx, mask, prev_actions))
    h0 = jnp.zeros((idx.shape[0], cfg.hidden)) if h0 is None else h0
    carry, hs = gru_scan(nets.gru, params["gru"], h0, x, resets, unroll=cfg.unroll)
    return carry, head_logits(nets, params, hs)


def logits_from_indices(params, cfg: ProxyConfig, vq_params, idx, mask, prev_actions, resets=None):
    """Per-factor code logits [B, T, M, K] from code indices idx [B, T, M] (observed read only)."""
    return run_from_indices(params, cfg, vq_params, idx, mask, prev_actions, resets)[1]


def logits(params, cfg: ProxyConfig, vq_params, vq_cfg, obs, mask, prev_actions, resets=None):
    """Per-factor code logits [B, T, M, K] over windows obs/mask [B, T, M], prev_actions [B, T, A]."""
    idx = true_indices(vq_params, vq_cfg, obs, mask)
    return logits_from_indices(params, cfg, vq_params, idx, mask, prev_actions, resets)


def masked_cross_entropy(logits_, target_idx, mask, valid=None):
    """Eq. (6): CE averaged over masked factors (mask == 0) at valid steps; observed ignored."""
    ce = optax.softmax_cross_entropy_with_integer_labels(logits_, target_idx)
    w = 1.0 - mask
    if valid is not None:
        w = w * valid[..., None]
    n = jnp.maximum(w.sum(), 1.0)
    correct = (jnp.argmax(logits_, -1) == target_idx).astype(jnp.float32)
    return (ce * w).sum() / n, (correct * w).sum() / n


def keep_reading(cfg: ProxyConfig, logits_, mask):
    """[B, M]: 1 where a factor's code is its reading's own, 0 where it comes from the head.
    The paper's proxy keeps every observed factor's reading; the noise-aware one takes every
    code from its head, or, gated, an observed factor's only where the head is confident."""
    if cfg.corruption != "train":
        return mask
    if cfg.corruption_gate <= 0.0:
        return jnp.zeros_like(mask)
    confident = jnp.max(jax.nn.softmax(logits_, axis=-1), axis=-1) >= cfg.corruption_gate
    return jnp.where(jnp.logical_and(mask > 0, jnp.logical_not(confident)), 1.0, 0.0).astype(mask.dtype)


def predict_indices(logits_, true_idx, mask):
    """Observed factors keep their true code; masked factors take the head's argmax."""
    return jnp.where(mask > 0, true_idx, jnp.argmax(logits_, axis=-1).astype(jnp.int32))


def sample_indices(key, logits_, true_idx, mask):
    """Observed factors keep their true code; masked factors' codes are drawn from the head's
    categorical ω^i = softmax(logits) (Eq. (5)). key: one PRNG key per batch row [B, 2];
    logits_ [B, M, K], true_idx / mask [B, M]. Each row's draw depends on its own key only."""
    draw = jax.vmap(lambda k, lg: jax.random.categorical(k, lg, axis=-1))(key, logits_)
    return jnp.where(mask > 0, true_idx, draw.astype(jnp.int32))


def accuracy_by_position(logits_, target_idx, mask, valid, edges):
    """Masked-factor accuracy of the argmax per bin of the position in the sequence.

    logits_ [B, T, M, K], target_idx / mask [B, T, M], valid [B, T]; `edges` (static
    ascending ints e_0 < e_1 < ...) make bins [e_j, e_{j+1}). Returns (correct [J], counts [J]):
    per bin, the number of masked (factor, step) pairs predicted right and their number."""
    T = target_idx.shape[1]
    w = (1.0 - mask) * valid[..., None]
    correct = (jnp.argmax(logits_, -1) == target_idx).astype(jnp.float32) * w
    t = jnp.arange(T)
    bins = jnp.stack([(t >= lo) & (t < hi) for lo, hi in zip(edges[:-1], edges[1:])]).astype(jnp.float32)
    return (jnp.einsum("jt,btm->j", bins, correct), jnp.einsum("jt,btm->j", bins, w))


def batch_field(batch, name):
    """A window batch's field, whether the batch is a dict or a NamedTuple (Windows)."""
    return batch[name] if isinstance(batch, dict) else getattr(batch, name)


def loss(params, cfg: ProxyConfig, vq_params, vq_cfg, batch, mask, codes=None):
    """Masked CE on a window batch (observations, prev_actions, valid, starts) with masks [B,T,M].

    codes [B, T, M]: the frozen Φ codes of the windows' full states, when precomputed; the
    codes of observed factors are the same whether computed from full or masked states,
    since every factor has its own encoder.
    """
    if codes is None:
        codes = vq.encode_indices(vq_params, vq_cfg, batch_field(batch, "observations"))
    codes = jax.lax.stop_gradient(codes)
    lg = logits_from_indices(params, cfg, vq_params, codes, mask, batch_field(batch, "prev_actions"),
                             batch_field(batch, "starts"))
    ce, acc = masked_cross_entropy(lg, codes, mask, batch_field(batch, "valid"))
    return ce, {"proxy/loss": ce, "proxy/masked_acc": acc, "proxy/observed": mask.mean()}


def optimizer(cfg: ProxyConfig):
    return optax.adam(cfg.lr)


class ProxyState(NamedTuple):
    """The proxy's train state with sequences="episode": TrainState's fields plus the stream
    of the batch's rows (`draw_episodes`: row, carry, eta, scenario, keep; each [B, ...];
    with corruption="train" also ckind, cstrength, ckey, ccarry)."""

    params: Any
    opt_state: Any
    step: Any
    stream: Any


def draw_episodes(key, cfg: ProxyConfig, episodes: ds.Episodes, batch_size: int, num_factors: int):
    """A fresh stream: per row the first row of a uniformly drawn episode (`episodes` indexed
    with from_start=True), a zero carry, η ~ U(eta_range), a scenario (0 dynamic / 1
    reduction, p = 1/2) and the reduction's factor mask `keep` [B, M] drawn with that η."""
    k_ep, k_eta, k_scen, k_keep = jax.random.split(key, 4)
    lo, hi = cfg.eta_range
    masks_lib.check_ratio(jnp.asarray([lo, hi]), "eta_range")
    n = episodes.window_starts.shape[0]
    eta = jax.random.uniform(k_eta, (batch_size,), minval=lo, maxval=hi)
    stream = {"row": episodes.window_starts[jax.random.randint(k_ep, (batch_size,), 0, n)],
              "carry": jnp.zeros((batch_size, cfg.hidden)),
              "eta": eta,
              "scenario": (jax.random.uniform(k_scen, (batch_size,)) < 0.5).astype(jnp.int32),
              "keep": (jax.random.uniform(k_keep, (batch_size, num_factors)) >= eta[:, None]).astype(jnp.float32)}
    if cfg.corruption == "train":
        # Folded from the key, so the draws above are those of the paper's proxy.
        k_on, k_kind, k_s, k_row = jax.random.split(jax.random.fold_in(key, 7), 4)
        on = jax.random.uniform(k_on, (batch_size,)) < cfg.corruption_share
        kind = jax.random.randint(k_kind, (batch_size,), 1, len(corruptions_lib.NAMES) + 1)
        c_lo, c_hi = cfg.corruption_range
        stream.update(ckind=jnp.where(on, kind, corruptions_lib.NONE).astype(jnp.int32),
                      cstrength=jax.random.uniform(k_s, (batch_size,), minval=c_lo, maxval=c_hi),
                      ckey=jax.random.split(k_row, batch_size),
                      ccarry=corruptions_lib.init_carry(batch_size, num_factors))
    return stream


def corrupted_codes(vq_params, vq_cfg, episodes: ds.Episodes, windows: ds.Windows, stream):
    """(Φ codes [B, T, M] of the windows' readings as each row's corruption shows them, the
    corruption carry after the window); the noise-aware variant's proxy inputs. A row's
    position in its episode is its row minus the episode's first, so the corruption state
    starts again at each episode's first step."""
    rows = corruptions_lib.Rows(stream["ckind"], stream["cstrength"], stream["ckey"])
    scale = jax.lax.stop_gradient(vq_params["norm"]["std"])
    pos = windows.rows - episodes.first[windows.rows]

    def step(carry, xs):
        obs, t = xs
        shown, carry = corruptions_lib.observe(rows, scale, carry, obs, t)
        return carry, shown

    carry, shown = jax.lax.scan(step, stream["ccarry"],
                                (jnp.swapaxes(windows.observations, 0, 1), jnp.swapaxes(pos, 0, 1)))
    idx = vq.encode_indices(vq_params, vq_cfg, jnp.swapaxes(shown, 0, 1))
    return jax.lax.stop_gradient(idx), carry


def stream_masks(key, stream, T: int, M: int):
    """[B, T, M] masks of the rows' next window: dynamic rows draw each (step, factor) with
    their η, reduction rows repeat their episode's `keep`."""
    eta = stream["eta"][:, None, None]
    dyn = (jax.random.uniform(key, (eta.shape[0], T, M)) >= eta).astype(jnp.float32)
    red = jnp.broadcast_to(stream["keep"][:, None, :], dyn.shape)
    return jnp.where(stream["scenario"][:, None, None] == masks_lib.REDUCTION, red, dyn)


def create_state(key, params, cfg: ProxyConfig, episodes: ds.Episodes, num_factors: int):
    """The proxy phase's initial state: a TrainState ("windows"), or a ProxyState with a
    fresh stream ("episode"; `episodes` from `sequence_index`)."""
    opt_state = optimizer(cfg).init(params)
    step = jnp.zeros((), jnp.int32)
    if cfg.sequences == "windows":
        return training.TrainState(params, opt_state, step)
    return ProxyState(params, opt_state, step, draw_episodes(key, cfg, episodes, cfg.batch_size, num_factors))


def stream_loss(params, cfg: ProxyConfig, vq_params, windows, codes, mask, h0, inputs=None):
    """Masked CE over the rows' current windows from their stored carries h0 [B, H];
    aux = (metrics, carry after the window). `inputs` [B, T, M]: the codes the proxy reads
    (default `codes`, the targets); the noise-aware variant reads corrupted ones and is
    trained on every factor."""
    inputs = codes if inputs is None else inputs
    carry, lg = run_from_indices(params, cfg, vq_params, inputs, mask, windows.prev_actions,
                                 windows.starts, jax.lax.stop_gradient(h0))
    ce, acc = masked_cross_entropy(lg, codes, mask, windows.valid)
    metrics = {"proxy/loss": ce, "proxy/masked_acc": acc, "proxy/observed": mask.mean()}
    if cfg.corruption == "train":
        ce, acc_all = masked_cross_entropy(lg, codes, jnp.zeros_like(mask), windows.valid)
        metrics.update({"proxy/loss": ce, "proxy/acc_all": acc_all})
    return ce, (metrics, carry)


def make_stream_update(cfg: ProxyConfig, vq_cfg=None):
    """update(state: ProxyState, (episodes, vq_params, codes [N, M]), key) -> (state, metrics):
    trains on each row's next `window` steps from its stored carry, then advances the rows
    (a row past its episode's end starts a new one). vq_cfg: needed with corruption="train"
    (the corrupted readings are encoded)."""
    opt = optimizer(cfg)
    if cfg.corruption == "train" and vq_cfg is None:
        raise ValueError("make_stream_update: corruption='train' needs vq_cfg")

    def update(state: ProxyState, batch, key):
        episodes, vq_params, all_codes = batch
        k_mask, k_new = jax.random.split(key)
        st = state.stream
        windows = ds.windows_at(episodes, st["row"], cfg.window)
        codes = jax.lax.stop_gradient(all_codes[windows.rows])
        B, T, M = codes.shape
        mask = stream_masks(k_mask, st, T, M)
        inputs, moved_c = None, {}
        if cfg.corruption == "train":
            inputs, ccarry = corrupted_codes(vq_params, vq_cfg, episodes, windows, st)
            moved_c = {"ccarry": ccarry}
        grads, (metrics, carry) = jax.grad(stream_loss, has_aux=True)(
            state.params, cfg, vq_params, windows, codes, mask, st["carry"], inputs)
        ts = training.apply_gradients(training.TrainState(state.params, state.opt_state, state.step), grads, opt)
        nxt = st["row"] + T
        done = nxt > episodes.last[st["row"]]
        fresh = draw_episodes(k_new, cfg, episodes, B, M)
        moved = {**st, "row": nxt, "carry": carry, **moved_c}
        stream = jax.tree.map(lambda f, o: jnp.where(done.reshape(done.shape + (1,) * (o.ndim - 1)), f, o),
                              fresh, moved)
        return ProxyState(ts.params, ts.opt_state, ts.step, stream), metrics

    return update


def make_update(cfg: ProxyConfig, vq_cfg):
    """The proxy phase's update for cfg.sequences: `make_stream_update` ("episode"; batch =
    (episodes, vq_params, codes [N, M])) or `make_window_update` ("windows")."""
    return make_stream_update(cfg, vq_cfg) if cfg.sequences == "episode" else make_window_update(cfg, vq_cfg)


def make_batch_sampler(cfg: ProxyConfig):
    """The sampler paired with `make_update`: "episode" hands the data through (the update
    reads its rows from the stream); "windows" draws windows (`make_sampler`)."""
    if cfg.sequences == "episode":
        return lambda key, data: data
    return make_sampler(sample_sequences(cfg))


def make_window_update(cfg: ProxyConfig, vq_cfg):
    """update(state, (windows, vq_params[, codes [B, T, M]]), key) -> (state, metrics).

    The frozen encoder travels with the batch so one jitted update serves every seed under
    vmap. Masks are drawn in the update: the scenario alternates with the step (dynamic,
    reduction, ...), η ~ U(cfg.eta_range) per window.
    """
    opt = optimizer(cfg)

    def update(state: training.TrainState, batch, key):
        windows, vq_params, *codes = batch
        obs = batch_field(windows, "observations")
        B, T, M = obs.shape
        mask = masks_lib.training_masks(key, state.step, B, T, M, cfg.eta_range)
        codes = codes[0] if codes else None
        grads, metrics = jax.grad(loss, has_aux=True)(state.params, cfg, vq_params, vq_cfg, windows, mask, codes)
        return training.apply_gradients(state, grads, opt), metrics

    return update


def sequence_index(cfg: ProxyConfig, data: ds.Transitions) -> ds.Episodes:
    """Where training sequences may start (cfg.sequences): only at episodes' first rows
    ("episode"), or at any row ("windows")."""
    return ds.make_episodes(data, min_len=1, from_start=cfg.sequences == "episode")


def sample_sequences(cfg: ProxyConfig):
    """sample(key, episodes) -> Windows [cfg.batch_size, cfg.window] from `sequence_index`."""
    return lambda key, episodes: ds.sample_windows(key, episodes, cfg.batch_size, cfg.window)


def make_sampler(sample_windows):
    """sample(key, (source, vq_params[, codes [N, M]])) -> (windows, vq_params[, codes [B, T, M]]).

    With precomputed dataset codes, the windows' codes are gathered by their `rows`, so the
    frozen encoder does not run in the update at all.
    """

    def sample(key, data):
        source, vq_params, *codes = data
        windows = sample_windows(key, source)
        if not codes:
            return windows, vq_params
        return windows, vq_params, codes[0][batch_field(windows, "rows")]

    return sample


def make_train(cfg: ProxyConfig, vq_params, vq_cfg, sample_windows, source=None):
    """train(state, key, n) -> (state, metrics[n]) on mid-episode windows (`make_window_update`);
    `sample_windows(key, source) -> windows`."""
    return training.scan_updates(make_window_update(cfg, vq_cfg), make_sampler(sample_windows), (source, vq_params))


def make_stream_train(cfg: ProxyConfig, vq_params, vq_cfg, episodes: ds.Episodes):
    """train(state: ProxyState, key, n) -> (state, metrics[n]) on histories from episode
    starts (`make_stream_update`); `episodes` from `sequence_index`."""
    codes = vq.encode_indices(vq_params, vq_cfg, episodes.data.observations)
    return training.scan_updates(make_stream_update(cfg, vq_cfg), lambda key, data: data,
                                 (episodes, vq_params, codes))


def init_carry(cfg: ProxyConfig, batch_size: int):
    return jnp.zeros((batch_size, cfg.hidden))


def step_logits(params, cfg: ProxyConfig, vq_params, vq_cfg, carry, obs, mask, prev_action):
    """One GRU step: obs/mask [B, M], prev_action [B, A] -> (logits [B, M, K], carry)."""
    nets = Nets(cfg, *_sizes(vq_params))
    x = nets.embed.apply(params["embed"], step_inputs(params, cfg, vq_params, vq_cfg, obs, mask, prev_action))
    carry, h = nets.gru.apply(params["gru"], carry, x)
    return head_logits(nets, params, h), carry


def step(params, cfg: ProxyConfig, vq_params, vq_cfg, carry, obs, mask, prev_action, key=None):
    """Single step for acting: obs/mask [B, M], prev_action [B, A] -> (idx [B, M], carry).

    With `key` (one PRNG key per row, [B, 2]) masked codes follow cfg.execution (sampled from
    ω^i, or the argmax); without it they are the argmax (the mode of ω^i). With
    cfg.corruption="train" every factor's code is the head's, observed or not (with
    cfg.corruption_gate g > 0: an observed factor's only where its head's top probability is
    >= g)."""
    lg, carry = step_logits(params, cfg, vq_params, vq_cfg, carry, obs, mask, prev_action)
    true = true_indices(vq_params, vq_cfg, obs, mask)
    predicted = keep_reading(cfg, lg, mask)   # 1 = the reading's own code, 0 = from the head
    if key is not None and cfg.execution == "sample":
        idx = sample_indices(key, lg, true, predicted)
    else:
        idx = predict_indices(lg, true, predicted)
    if cfg.corruption == "train" and cfg.corruption_gate > 0.0:
        # a reading the gate overrides takes the code its head is confident in (the argmax);
        # masked factors keep the execution rule
        overridden = jnp.logical_and(mask > 0, predicted == 0)
        idx = jnp.where(overridden, jnp.argmax(lg, axis=-1).astype(jnp.int32), idx)
    return idx, carry


def represent(params, cfg, vq_params, vq_cfg, carry, obs, mask, prev_action, key=None):
    """Φ̃(τ) for the decision head (`vq.head_features` of the predicted codes), and the new
    carry; `key` [B, 2] as in `step` (the deployed policy always passes it)."""
    idx, carry = step(params, cfg, vq_params, vq_cfg, carry, obs, mask, prev_action, key)
    return vq.head_features(vq_params, vq_cfg, idx), carry
