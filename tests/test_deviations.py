"""The deviation experiments' head-training options: LayerNorm in the first hidden layer
(nets.MLP / IQLConfig.layer_norm) and resuming runs written before it existed, the "state_scaled"
head input, the head-only variants and their reuse rule, `deviations eval --methods`, and the
rank and variance statistics of `deviations inputs`."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from order_jax import iql
from order_jax.experiments import deviations
from order_jax.nets import MLP


def _numpy_mlp(p, x, layer_norm, eps=1e-6):
    """The MLP's forward pass written out in numpy: Dense, (LayerNorm on layer 0), ReLU."""
    layers = sorted(k for k in p if k.startswith("Dense_"))
    for i, name in enumerate(layers):
        x = x @ np.asarray(p[name]["kernel"]) + np.asarray(p[name]["bias"])
        if i == len(layers) - 1:
            break
        if i == 0 and layer_norm:
            mu = x.mean(-1, keepdims=True)
            var = ((x - mu) ** 2).mean(-1, keepdims=True)
            x = (x - mu) / np.sqrt(var + eps) * np.asarray(p["LayerNorm_0"]["scale"]) + np.asarray(p["LayerNorm_0"]["bias"])
        x = np.maximum(x, 0.0)
    return x


@pytest.mark.parametrize("layer_norm", [False, True])
@pytest.mark.slow
def test_mlp_matches_a_numpy_forward_pass(layer_norm):
    net = MLP((16, 8, 3), layer_norm=layer_norm)
    x = np.asarray(jax.random.normal(jax.random.PRNGKey(0), (5, 4)))
    params = net.init(jax.random.PRNGKey(1), x)
    # Non-trivial LayerNorm scale/offset and biases, so each enters the comparison.
    params = jax.tree_util.tree_map(
        lambda a: a + 0.1 * jax.random.normal(jax.random.PRNGKey(a.size), a.shape), params)
    assert ("LayerNorm_0" in params["params"]) == layer_norm
    np.testing.assert_allclose(np.asarray(net.apply(params, x)), _numpy_mlp(params["params"], x, layer_norm),
                               rtol=2e-4, atol=2e-5)


def test_layer_norm_makes_the_first_layer_blind_to_input_scale():
    # With zero first-layer bias (flax's init), LayerNorm(W(a·x)) = LayerNorm(Wx) for a > 0:
    # scaling the input by 50 leaves the output unchanged; without LayerNorm it does not.
    x = jax.random.normal(jax.random.PRNGKey(0), (6, 5))
    for ln, same in ((True, True), (False, False)):
        net = MLP((32, 32, 2), layer_norm=ln)
        p = net.init(jax.random.PRNGKey(2), x)
        close = np.allclose(net.apply(p, x), net.apply(p, 50.0 * x), rtol=1e-3, atol=1e-4)
        assert close == same


@pytest.mark.slow
def test_iql_layer_norm_reaches_actor_critics_value_and_act():
    cfg = iql.IQLConfig(hidden=(8, 8), layer_norm=True, steps=10)
    state = iql.init(jax.random.PRNGKey(0), cfg, 4, 2)
    assert "LayerNorm_0" in state.actor.params["params"]["MLP_0"]
    assert {"LayerNorm_0"} <= set(state.critic.params["params"]["q1"]) & set(state.critic.params["params"]["q2"])
    assert "LayerNorm_0" in state.value.params["params"]["MLP_0"]
    ref = iql.init(jax.random.PRNGKey(0), iql.IQLConfig(hidden=(8, 8), steps=10), 4, 2)
    assert "LayerNorm_0" not in ref.actor.params["params"]["MLP_0"]      # the reference default
    # act() builds the same network: tanh of the mean head on the numpy forward pass.
    x = np.asarray(jax.random.normal(jax.random.PRNGKey(3), (3, 4)))
    p = state.actor.params["params"]
    h = _numpy_mlp({**p["MLP_0"]}, x, True)
    h = np.maximum(h, 0.0)              # activate_final: the hidden MLP's last layer is ReLU'd too
    want = np.tanh(h @ np.asarray(p["Dense_0"]["kernel"]) + np.asarray(p["Dense_0"]["bias"]))
    np.testing.assert_allclose(np.asarray(iql.act(cfg, state.actor.params, x)), want, rtol=2e-4, atol=2e-5)


def test_head_variants_keep_the_faithful_vq_and_proxy_training():
    base = deviations.variant_config("faithful", (0, 1, 2))
    assert base.head.layer_norm is False and base.vq.head_input == "standardized"
    for name, subs in deviations.HEAD_VARIANTS.items():
        cfg = deviations.variant_config(name, (0, 1, 2))
        assert cfg.raw == base.raw and cfg.proxy == base.proxy, name
        assert (cfg.head, cfg.vq) != (base.head, base.vq), name
        for part, fields in subs.items():
            for k, v in fields.items():
                assert getattr(getattr(cfg, part), k) == v, (name, part, k)


@pytest.mark.slow
def test_state_scaled_head_input_matches_numpy():
    from order_jax import vq

    cfg = vq.VQConfig(num_codes=5, code_dim=2, head_input="state_scaled")
    obs_std = np.array([0.5, 3.0, 0.01])
    params = vq.init(jax.random.PRNGKey(0), cfg, 3, mean=np.zeros(3), std=obs_std)
    idx = np.array([[0, 4, 2], [3, 3, 1]])
    cb = np.asarray(params["codebook"])                       # [M, K, D]
    want = np.stack([(cb[m, idx[:, m]] - cb[m].mean(0)) / cb[m].std(0) * obs_std[m] for m in range(3)], axis=1)
    got = np.asarray(vq.head_features(params, cfg, jnp.asarray(idx)))
    np.testing.assert_allclose(got, want.reshape(2, 6), rtol=1e-5, atol=1e-6)
    assert vq.head_dim(cfg, 3) == 6


def _fake_run(tmp_path, name, cfg):
    d = tmp_path / name
    for p in ("vq", "head", "proxy"):
        (d / "checkpoints" / p / "1").mkdir(parents=True)
        (d / "checkpoints" / p / "1" / "marker").write_text(f"{name}/{p}")
    (d / "config.json").write_text(json.dumps(cfg.to_dict()))
    return d


@pytest.mark.parametrize("name", sorted(deviations.HEAD_VARIANTS))
def test_head_variant_reuses_vq_and_proxy_but_not_the_head(tmp_path, name):
    src = _fake_run(tmp_path, "faithful", deviations.variant_config("faithful", (0, 1, 2)))
    cfg = deviations.variant_config(name, (0, 1, 2))
    with pytest.raises(ValueError, match="--reuse head"):
        deviations.reuse_phases(cfg, tmp_path / "bad", src, ("vq", "head"))
    assert not (tmp_path / "bad").exists()
    out = tmp_path / name
    deviations.reuse_phases(cfg, out, src, ("vq", "proxy"))
    assert (out / "checkpoints" / "proxy" / "1" / "marker").read_text() == "faithful/proxy"
    assert (out / "checkpoints" / "vq" / "1" / "marker").read_text() == "faithful/vq"
    assert not (out / "checkpoints" / "head").exists()
    assert json.loads((out / "config.json").read_text()) == cfg.to_dict()   # none to pass on
    # A source that records its data's fingerprint hands it on with the reused phases.
    fp = {"sha256": "ab" * 32, "rows": 7}
    cfg_src = json.loads((src / "config.json").read_text())
    (src / "config.json").write_text(json.dumps({**cfg_src, "dataset_fingerprint": fp}))
    deviations.reuse_phases(cfg, tmp_path / "with-fp", src, ("vq", "proxy"))
    assert json.loads((tmp_path / "with-fp" / "config.json").read_text()) == {
        **cfg.to_dict(), "dataset_fingerprint": fp}


def test_eval_methods_flag_rejects_unknown_methods(capsys):
    with pytest.raises(SystemExit) as e:
        deviations.main(["eval", "somewhere", "--out", "x.json", "--methods", "oracle,iql_r"])
    assert e.value.code == 2
    assert "--methods" in capsys.readouterr().err


def test_rank_statistics_on_hand_cases():
    np.testing.assert_allclose(deviations.rank_average([10, 30, 20, 20]), [0, 3, 1.5, 1.5])
    assert deviations.spearman([1, 2, 3, 4], [5, 9, 10, 100]) == pytest.approx(1.0)   # monotone
    assert deviations.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    # Ties: ranks x = (0.5, 0.5, 2, 3), y = (0, 1, 2, 3); Pearson of the ranks by hand = 0.9487
    assert deviations.spearman([1, 1, 2, 3], [1, 2, 3, 4]) == pytest.approx(0.9 / np.sqrt(0.9), rel=1e-6)
    assert deviations.spearman([1, 1, 1], [1, 2, 3]) == 0.0


def test_explained_variance_of_group_means():
    x = np.array([0.0, 2.0, 10.0, 12.0])
    # group means 1 and 11: residual variance 1, total variance 26
    assert deviations.explained(x, [0, 0, 1, 1]) == pytest.approx(1 - 1 / 26)
    assert deviations.explained(x, [0, 0, 0, 0]) == pytest.approx(0.0)
    assert deviations.explained(x, [0, 1, 2, 3]) == pytest.approx(1.0)


@pytest.mark.slow
def test_a_run_written_before_the_layer_norm_field_resumes(tmp_path):
    # config.json of a run trained before IQLConfig.layer_norm existed lacks the field; the
    # default (False) is the behaviour that run had, so resuming it is accepted, while a
    # run that does differ in the field is still refused, showing both values.
    from order_jax import config, pipeline

    cfg = config.preset("tiny", seeds=(0,))
    run = tmp_path / "run"
    pipeline.train(cfg, run, log=lambda _: None, phases=("vq",))
    saved = json.loads((run / "config.json").read_text())
    for part in ("head", "raw"):
        del saved[part]["layer_norm"]
    (run / "config.json").write_text(json.dumps(saved))
    pipeline.train(cfg, run, resume=True, log=lambda _: None, phases=("vq",))
    other = dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, layer_norm=True))
    with pytest.raises(pipeline.CheckpointError, match=r"head\.layer_norm \(run: False, now: True\)"):
        pipeline.train(other, run, resume=True, log=lambda _: None, phases=("vq",))


def test_linear_explains_on_hand_cases():
    x = np.array([0.0, 1.0, 2.0, 3.0])
    assert deviations.linear_explains(x, np.stack([2 * x + 1], 1)) == pytest.approx(1.0)
    # x on f = x² over x = 0..3: R² = cov(x, f)² / (var x · var f) = 15² / (5 · 49) by hand
    assert deviations.linear_explains(x, np.stack([x**2], 1)) == pytest.approx(225 / 245)


def test_train_from_a_run_of_another_env_trains_on_its_env_and_data(tmp_path, monkeypatch, capsys):
    # A walker2d source (e.g. reproduce's OUT/main): the variant's config takes the source's env
    # and dataset, so the reused vq and head pass reuse_phases' check and the proxy trains on the
    # same data; a conflicting --env is refused before anything is written.
    from order_jax import config, pipeline

    src_cfg = config.preset("quick", seeds=(0, 1), env="walker2d", dataset="w.hdf5")
    src = _fake_run(tmp_path, "src", src_cfg)
    seen = {}

    def fake_train(cfg, out, resume, log, phases):
        seen.update(cfg=cfg, out=out, resume=resume, phases=phases)
        return {"policies": []}

    monkeypatch.setattr(pipeline, "train", fake_train)
    bad = tmp_path / "bad"
    rc = deviations.main(["train", "noise_aware", "--seeds", "0,1", "--out", str(bad), "--from", str(src),
                          "--reuse", "vq,head", "--env", "hopper"])
    assert rc == 2 and not bad.exists() and not seen
    assert "--env hopper" in capsys.readouterr().err
    rc = deviations.main(["train", "noise_aware", "--seeds", "0,1", "--out", str(tmp_path / "none"),
                          "--from", str(tmp_path / "missing"), "--reuse", "vq,head"])
    assert rc == 2 and not (tmp_path / "none").exists()
    out = tmp_path / "na"
    rc = deviations.main(["train", "noise_aware", "--seeds", "0,1", "--out", str(out), "--from", str(src),
                          "--reuse", "vq,head"])
    assert rc == 0
    assert (seen["cfg"].env, seen["cfg"].dataset) == ("walker2d", "w.hdf5")
    assert seen["cfg"].proxy.corruption == "train" and src_cfg.proxy.corruption != "train"
    assert seen["phases"] == ("proxy",) and seen["resume"]
    assert (out / "checkpoints" / "head" / "1" / "marker").read_text() == "src/head"
    saved = json.loads((out / "config.json").read_text())
    assert (saved["env"], saved["dataset"]) == ("walker2d", "w.hdf5")
    # Interrupted, then continued: the same command again, or --resume alone, resumes that run on
    # walker2d (not the options' hopper default) without copying the reused phases again.
    (out / "checkpoints" / "head" / "1" / "marker").write_text("trained here")
    for argv in (["--from", str(src), "--reuse", "vq,head"], ["--resume", "--phases", "proxy"]):
        seen.clear()
        assert deviations.main(["train", "noise_aware", "--seeds", "0,1", "--out", str(out), *argv]) == 0
        assert (seen["cfg"].env, seen["cfg"].dataset, seen["resume"]) == ("walker2d", "w.hdf5", True)
        assert (out / "checkpoints" / "head" / "1" / "marker").read_text() == "trained here"
    assert deviations.main(["train", "noise_aware", "--out", str(out), "--resume", "--env", "hopper"]) == 2
