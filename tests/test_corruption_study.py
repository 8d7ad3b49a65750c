"""order_jax.experiments.corruption_study: eval.py outputs of several training seeds summarised
(mean over training seeds, s.e. over them, seed-paired differences), checked on hand-made
files with hand-computed numbers; files of different sweeps are refused naming the file."""

import json
import math

import pytest

from order_jax.experiments import corruption_study


def _eval_doc(seed, order, iql, oracle=50.0):
    """An eval.py JSON of one training seed: 1 scenario x 2 strengths."""
    spec = lambda **kw: {"train_seed": seed, "kind": "x", **kw}  # noqa: E731
    return {"env": "hopper", "scenarios": ["noise"], "ratios": [0.0, 0.5], "seeds": [0, 1],
            "episodes": 10, "episode_length": 1000, "corruption_scale": [1.0] * 11,
            "command": f"eval.py run{seed}", "backend": "native", "total_wall_s": 1.0,
            "methods": {
                "order": {"score_mean": [order], "score_se": [[1.0, 2.0]], "spec": spec()},
                "iql_fz": {"score_mean": [iql], "score_se": [[1.5, 2.5]], "spec": spec(fill="zero")},
                "oracle": {"score_mean": [[oracle, oracle]], "score_se": [[1.0, 1.0]],
                           "spec": spec(full_state=True)}}}


def test_summary_means_standard_errors_and_paired_differences(tmp_path, capsys):
    files = []
    for seed, order, iql in ((0, [40.0, 30.0], [45.0, 20.0]), (1, [50.0, 34.0], [47.0, 22.0]),
                             (2, [45.0, 26.0], [46.0, 15.0])):
        f = tmp_path / f"s{seed}.json"
        f.write_text(json.dumps(_eval_doc(seed, order, iql)))
        files.append(str(f))
    out = tmp_path / "summary.json"
    assert corruption_study.main(files + ["--out", str(out), "--note", "load 3"]) == 0
    d = json.loads(out.read_text())
    assert d["train_seeds"] == [0, 1, 2] and d["note"] == "load 3" and len(d["evals"]) == 3
    o = d["methods"]["order"]
    assert o["score_mean"] == [[45.0, 30.0]] and o["se_over"] == "training seeds"
    # s.e. over seeds by hand: values 40, 50, 45 -> sd 5, se 5/sqrt(3); 30, 34, 26 -> sd 4
    assert o["score_se"][0][0] == pytest.approx(5 / math.sqrt(3))
    assert o["score_se"][0][1] == pytest.approx(4 / math.sqrt(3))
    # ORDER − IQL_FZ per seed: s = 0.5: 10, 12, 11 -> mean 11, sd 1
    p = d["paired"]["order-iql_fz"]
    assert p["mean"][0][1] == pytest.approx(11.0) and p["se"][0][1] == pytest.approx(1 / math.sqrt(3))
    assert p["mean"][0][0] == pytest.approx(-1.0)                 # 40−45, 50−47, 45−46
    assert d["methods"]["oracle"]["full_state"] and not o["full_state"]
    assert "per_episode" not in json.dumps(d) and "returns" not in d["methods"]["order"]


def test_one_seed_keeps_its_episode_standard_error(tmp_path):
    f = tmp_path / "s0.json"
    f.write_text(json.dumps(_eval_doc(0, [40.0, 30.0], [45.0, 20.0])))
    d = corruption_study.summarise([(str(f), json.loads(f.read_text()))])
    assert d["methods"]["order"]["score_se"] == [[1.0, 2.0]]
    assert d["methods"]["order"]["se_over"] == "episodes"


def test_files_of_different_sweeps_or_a_repeated_seed_are_refused(tmp_path, capsys):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_eval_doc(0, [1.0, 2.0], [1.0, 2.0])))
    other = _eval_doc(1, [1.0, 2.0], [1.0, 2.0])
    other["ratios"] = [0.0, 0.25]
    b.write_text(json.dumps(other))
    assert corruption_study.main([str(a), str(b), "--out", str(tmp_path / "o.json")]) == 2
    err = capsys.readouterr().err
    assert f"{b}: field 'ratios'" in err and not (tmp_path / "o.json").exists()
    assert corruption_study.main([str(a), str(a), "--out", str(tmp_path / "o.json")]) == 2
    assert "given twice" in capsys.readouterr().err


def _tagged_study(tmp_path, runs) -> dict:
    """corruption_study over one eval file per (tag, ORDER scores[, training seed, default 1]),
    the first untagged; returns the summary."""
    args = []
    for tag, scores, *seed in runs:
        f = tmp_path / f"{tag}.json"
        f.write_text(json.dumps(_eval_doc(seed[0] if seed else 1, scores, [45.0, 20.0])))
        args.append(str(f) if tag is None else f"{tag}={f}")
    out = tmp_path / "o.json"
    assert corruption_study.main(args + ["--out", str(out)]) == 0
    return json.loads(out.read_text())


def test_a_tag_names_another_runs_methods_and_pairs_them(tmp_path):
    d = _tagged_study(tmp_path, ((None, [40.0, 30.0]), ("noise_aware", [41.0, 36.0])))
    assert {"order", "order_noise_aware", "iql_fz_noise_aware"} <= set(d["methods"])
    assert d["train_seeds"] == [1]
    assert d["paired"]["order_noise_aware-order"]["mean"] == [[1.0, 6.0]]


def test_every_tagged_order_is_paired_with_the_plain_one(tmp_path):
    d = _tagged_study(tmp_path, ((None, [40.0, 30.0]), ("noise_aware", [41.0, 36.0]), ("gate0.9", [38.0, 33.0])))
    assert list(d["paired"]) == ["order-iql_fz", "order_noise_aware-order", "order_gate0.9-order"]
    assert d["paired"]["order_gate0.9-order"]["mean"] == [[-2.0, 3.0]]


def test_recorded_commands_name_no_machine_paths():
    cmd = "eval.py /srv/x/runs/quick --scenarios noise --out /srv/x/eval/s0.json --seeds 0,1"
    assert corruption_study.portable_command(cmd) == \
        "eval.py RUN_DIR --scenarios noise --out s0.json --seeds 0,1"


def test_a_tagged_order_of_other_training_seeds_is_not_paired(tmp_path):
    d = _tagged_study(tmp_path, ((None, [40.0, 30.0], 0), ("gate0.9", [41.0, 36.0], 1)))
    assert "order_gate0.9" in d["methods"] and "order_gate0.9-order" not in d["paired"]


def test_the_gate_table_labels_gates_and_shows_only_the_named_pairs(tmp_path):
    from order_jax.experiments import report

    doc = _tagged_study(tmp_path, ((None, [40.0, 30.0]), ("noise_aware", [10.0, 9.0]), ("gate0.6", [38.0, 33.0])))
    rows = report._corruption_table(lambda path: doc, "x.json", pairs=("order_gate0.6-order",)).splitlines()
    assert "| noise | ORDER, noise-aware proxy, gate 0.6 | 38.0 ± 1.0 | 33.0 ± 2.0 |" in rows
    assert "| noise | gate 0.6 − plain ORDER, seed-paired | -2.0 | 3.0 |" in rows
    assert not any("noise-aware − plain ORDER" in r for r in rows)


def test_methods_of_one_seed_from_two_files_join_and_iql_r_is_paired_with_order(tmp_path):
    # IQL_R evaluated later into its own file per seed: it joins that seed's other methods, and
    # ORDER − IQL_R is paired seed by seed (hand-computed below).
    docs = []
    for seed, order, r in ((0, [40.0, 30.0], [20.0, 10.0]), (1, [50.0, 34.0], [22.0, 16.0])):
        docs.append((f"main{seed}", _eval_doc(seed, order, [1.0, 1.0])))
        d = _eval_doc(seed, order, [1.0, 1.0])
        d["methods"] = {"iql_r": {"score_mean": [r], "score_se": [[1.0, 1.0]],
                                  "spec": {"train_seed": seed, "kind": "iql_r"}}}
        docs.append((f"r{seed}", d))
    out = corruption_study.summarise(docs)
    assert out["train_seeds"] == [0, 1] and out["methods"]["iql_r"]["score_mean"] == [[21.0, 13.0]]
    p = out["paired"]["order-iql_r"]
    assert p["mean"] == [[24.0, 19.0]]                              # (20, 28) and (20, 18)
    assert p["se"][0][0] == pytest.approx(4.0) and p["se"][0][1] == pytest.approx(1.0)
    assert "order-iql_r_norew" not in out["paired"]                  # not evaluated: no pair
    docs.append(("again", docs[1][1]))
    with pytest.raises(ValueError, match="given twice"):
        corruption_study.summarise(docs)
