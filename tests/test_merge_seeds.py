"""experiments.merge_seeds: a committed reproduce file split by training seed and joined again
gives back the numbers reproduce computed from the evaluations themselves; hand-made curves
against a numpy loop; the refusals (overlapping seeds, a different sweep, a different fixed
function) name the file and the field, exit 2 and write nothing."""

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from order_jax.experiments import merge_seeds

ROOT = Path(__file__).resolve().parents[1]
HOPPER = ROOT / "docs" / "results" / "repro-hopper-medium-quick.json"


def _subset(results: dict, seeds) -> dict:
    """The file as if only `seeds` had been trained (per-seed means kept, the rest stale on
    purpose: the merge must not read them)."""
    out = copy.deepcopy(results)
    out["train_seeds"] = list(seeds)
    groups = [out["methods"]] + ([out["fixed"]["methods"]] if "fixed" in out else [])
    for g in groups:
        for c in g.values():
            c["per_seed_mean"] = {k: v for k, v in c["per_seed_mean"].items() if int(k) in seeds}
            c["score_mean"] = c["score_se"] = "stale"
            c.pop("seed_stats", None)
    return out


def _write(tmp_path, name, obj) -> str:
    p = tmp_path / name
    p.write_text(json.dumps(obj))
    return str(p)


def test_split_and_joined_committed_file_gives_back_reproduces_numbers(tmp_path):
    full = json.loads(HOPPER.read_text())
    assert full["train_seeds"] == [0, 1, 2]
    a = _write(tmp_path, "a.json", _subset(full, [0, 2]))
    b = _write(tmp_path, "b.json", _subset(full, [1]))
    merged = merge_seeds.merge([a, b])
    assert merged["train_seeds"] == [0, 1, 2]
    assert set(merged["methods"]) == set(full["methods"])
    for group, ref in ((merged["methods"], full["methods"]),
                       (merged["fixed"]["methods"], full["fixed"]["methods"])):
        for m, c in group.items():
            # reproduce.aggregate computed these from the SweepResults of the evaluation
            np.testing.assert_allclose(c["score_mean"], ref[m]["score_mean"], rtol=1e-6, atol=1e-9)
            np.testing.assert_allclose(c["score_se"], ref[m]["score_se"], rtol=1e-6, atol=1e-9)
            assert c["se_over"] == "training seeds"
            for row, ref_row in zip(c["seed_stats"], ref[m]["seed_stats"]):
                for cell, ref_cell in zip(row, ref_row):
                    assert cell["n"] == ref_cell["n"] == 3
                    assert cell["iqm"] == pytest.approx(ref_cell["iqm"], rel=1e-6)
    assert [s["train_seeds"] for s in merged["sources"]] == [[0, 2], [1]]
    assert merged["fixed"]["mask"] == full["fixed"]["mask"]


def _curve(per_seed: dict, ratios=(0.0, 0.5)) -> dict:
    return {"ratios": list(ratios), "scenarios": ["dynamic", "reduction"], "episodes_per_seed": 10,
            "episode_length": 1000, "score_mean": None, "score_se": None,
            "per_seed_mean": {str(s): v for s, v in per_seed.items()}}


def _file(seeds, values, methods=("order", "iql_fz"), **top) -> dict:
    d = {"env": "hopper", "preset": "quick", "dataset": "default", "default_codebook_size": 40,
         "codebook_size_of": {}, "train_seeds": list(seeds),
         "methods": {m: _curve({s: values[m][s] for s in seeds}) for m in methods}}
    d.update(top)
    return d


def _values(n_seeds=5):
    rng = np.random.default_rng(3)
    return {m: {s: rng.uniform(0, 100, (2, 2)).tolist() for s in range(n_seeds)}
            for m in ("order", "iql_fz", "continuous")}


def test_hand_made_curves_against_a_numpy_loop(tmp_path):
    v = _values()
    a = _write(tmp_path, "a.json", _file([0, 1, 2], v, methods=("order", "iql_fz", "continuous")))
    b = _write(tmp_path, "b.json", _file([3, 4], v))
    merged = merge_seeds.merge([a, b])
    assert merged["train_seeds"] == [0, 1, 2, 3, 4]
    # continuous was trained on seeds 0-2 only: not merged, and said so
    assert "continuous" not in merged["methods"]
    assert merged["dropped_methods"] == {"continuous": [a]}
    for m in ("order", "iql_fz"):
        c = merged["methods"][m]
        for i in range(2):
            for j in range(2):
                xs = [v[m][s][i][j] for s in range(5)]
                mean = sum(xs) / 5
                se = math.sqrt(sum((x - mean) ** 2 for x in xs) / 4) / math.sqrt(5)
                assert c["score_mean"][i][j] == pytest.approx(mean, rel=1e-12)
                assert c["score_se"][i][j] == pytest.approx(se, rel=1e-12)
                assert c["seed_stats"][i][j]["n"] == 5
                # 5 values: the IQM keeps the middle 3
                assert c["seed_stats"][i][j]["iqm"] == pytest.approx(np.mean(sorted(xs)[1:4]), rel=1e-12)


def _overlap(d):
    zeros = [[0.0, 0.0], [0.0, 0.0]]
    d["train_seeds"] = [2, 3]
    d["methods"] = {m: _curve({2: zeros, 3: zeros}) for m in d["methods"]}


def _with_fixed(d):
    d["fixed"] = {"mask": [1, 0], "hidden_share": 0.5, "hidden_factors": ["b"],
                  "episodes_per_seed": 40, "methods": {}}


@pytest.mark.parametrize("change, field", [
    (_overlap, "training seed 2"),
    (lambda d: d["methods"]["order"].update(ratios=[0.0, 0.7]), "methods.order.ratios"),
    (lambda d: d["methods"]["iql_fz"].update(episodes_per_seed=20), "methods.iql_fz.episodes_per_seed"),
    (lambda d: d.update(preset="paper"), "preset"),
    (lambda d: d.update(raw_input="standardized"), "raw_input"),
    # the other file records none: the quick preset's 20k
    (lambda d: d.update(iql_updates=100_000), "iql_updates"),
    (_with_fixed, "no fixed observation function"),
])
def test_refusals_name_file_and_field_exit_2_and_write_nothing(tmp_path, capsys, change, field):
    v = _values()
    a = _write(tmp_path, "a.json", _file([0, 1, 2], v))
    bad = _file([3, 4], v)
    change(bad)
    b = _write(tmp_path, "b.json", bad)
    out = tmp_path / "merged.json"
    # the fixed-function case: the first file has none, the second has one
    files = [b, a] if "no fixed" in field else [a, b]
    assert merge_seeds.main([*files, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and field in err
    assert (a in err) or (b in err)
    assert not out.exists()


def test_fixed_functions_must_match(tmp_path, capsys):
    v = _values()
    fixed = lambda seeds, mask: {"mask": mask, "hidden_share": 0.5, "hidden_factors": ["x"],
                                 "episodes_per_seed": 80,
                                 "methods": {"order": {**_curve({s: v["order"][s] for s in seeds}),
                                                       "ratios": [0.5], "scenarios": ["fixed"]}}}
    a = _write(tmp_path, "a.json", _file([0, 1, 2], v, fixed=fixed([0, 1, 2], [1, 0])))
    b = _write(tmp_path, "b.json", _file([3, 4], v, fixed=fixed([3, 4], [0, 1])))
    assert merge_seeds.main([a, b, "--out", str(tmp_path / "m.json")]) == 2
    assert "fixed.mask" in capsys.readouterr().err
    b = _write(tmp_path, "b.json", _file([3, 4], v, fixed=fixed([3, 4], [1, 0])))
    assert merge_seeds.main([a, b, "--out", str(tmp_path / "m.json")]) == 0
    merged = json.loads((tmp_path / "m.json").read_text())
    assert sorted(merged["fixed"]["methods"]["order"]["per_seed_mean"], key=int) == ["0", "1", "2", "3", "4"]


def test_fixed_curves_seeds_and_ragged_grids_are_refused(tmp_path, capsys):
    v = _values()
    fixed = lambda seeds: {"mask": [1, 0], "hidden_share": 0.5, "hidden_factors": ["x"],  # noqa: E731
                           "episodes_per_seed": 80,
                           "methods": {"order": {**_curve({s: v["order"][s] for s in seeds}),
                                                 "ratios": [0.5], "scenarios": ["fixed"]}}}
    a = _write(tmp_path, "a.json", _file([0, 1, 2], v, fixed=fixed([0, 1, 2])))
    # the second file's fixed curve holds seed 0, not its own seeds 3 and 4
    b = _write(tmp_path, "b.json", _file([3, 4], v, fixed=fixed([0, 4])))
    assert merge_seeds.main([a, b, "--out", str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err
    assert f"{b}: fixed.methods.order.per_seed_mean has seeds [0, 4]" in err
    ragged = _file([3, 4], v)
    ragged["methods"]["order"]["per_seed_mean"]["4"] = [[1.0], [2.0, 3.0]]
    b = _write(tmp_path, "b.json", ragged)
    a = _write(tmp_path, "a.json", _file([0, 1, 2], v))
    assert merge_seeds.main([a, b, "--out", str(tmp_path / "m.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert "methods.order.per_seed_mean" in err and err.count("\n") == 0
    assert not (tmp_path / "m.json").exists()


def test_sources_tell_two_runs_results_apart(tmp_path):
    v = _values()
    (tmp_path / "run1").mkdir(), (tmp_path / "run2").mkdir()
    a = tmp_path / "run1" / "results.json"
    b = tmp_path / "run2" / "results.json"
    a.write_text(json.dumps(_file([0, 1, 2], v)))
    b.write_text(json.dumps(_file([3, 4], v)))
    merged = merge_seeds.merge([str(a), str(b)])
    assert [s["file"] for s in merged["sources"]] == ["run1/results.json", "run2/results.json"]


def test_files_of_other_data_under_one_name_are_refused(tmp_path, capsys):
    # reproduce records the data's sha256: two files naming the same dataset file but trained on
    # different data are refused; a file without the record (older) joins, and the merged file
    # keeps the record.
    v = _values()
    fp = {"sha256": "a" * 64, "transitions": 10}
    a = _write(tmp_path, "a.json", dict(_file([0, 1, 2], v), dataset_fingerprint=fp))
    old = _write(tmp_path, "old.json", _file([3], v))
    assert merge_seeds.merge([a, old])["dataset_fingerprint"] == fp
    other = _write(tmp_path, "b.json", dict(_file([3, 4], v), dataset_fingerprint=dict(fp, sha256="b" * 64)))
    out = tmp_path / "merged.json"
    assert merge_seeds.main([a, other, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "dataset_fingerprint.sha256" in err and other in err and err.count("\n") == 0
    assert not out.exists()


ALIGNMENT = ROOT / "docs" / "results" / "alignment-hopper-quick-reduction.json"


def _alignment_subset(doc: dict, seeds) -> dict:
    """The alignment file as if only `seeds` had been evaluated (the means stale on purpose)."""
    out = copy.deepcopy(doc)
    for v in out["variants"].values():
        for field in ("per_seed", "nmse_per_seed"):
            v[field] = {k: x for k, x in v[field].items() if int(k) in seeds}
        v["measure"] = v["measure_se"] = v["nmse"] = v["nmse_se"] = "stale"
    return out


def test_split_and_joined_alignment_file_gives_back_alignments_numbers(tmp_path):
    """Seeds 0, 1 and seed 2 of the committed Figure 6a file joined: the means and s.e. that
    experiments.alignment computed from the seeds' windows come back."""
    doc = json.loads(ALIGNMENT.read_text())
    a = _write(tmp_path, "a.json", _alignment_subset(doc, {0, 1}))
    b = _write(tmp_path, "b.json", _alignment_subset(doc, {2}))
    out = tmp_path / "merged.json"
    assert merge_seeds.main([a, b, "--out", str(out)]) == 0
    got = json.loads(out.read_text())
    assert got["scenario"] == doc["scenario"] and [s["file"] for s in got["sources"]] == ["a.json", "b.json"]
    for name, v in doc["variants"].items():
        g = got["variants"][name]
        assert g["per_seed"] == v["per_seed"] and g["nmse_per_seed"] == v["nmse_per_seed"]
        for field in ("measure", "measure_se", "nmse", "nmse_se"):
            np.testing.assert_allclose(g[field], v[field], rtol=1e-12, err_msg=f"{name}.{field}")


def test_hand_made_alignment_files_against_a_loop(tmp_path):
    def doc(per_seed):
        return {"scenario": "dynamic", "window": 4, "windows": 2, "variants": {"discrete": {
            "method": "order", "name": "code accuracy", "ratios": [0.1, 0.5],
            "measure": [0, 0], "measure_se": [0, 0], "nmse": [0, 0], "nmse_se": [0, 0],
            "per_seed": per_seed, "nmse_per_seed": {k: [2 * x for x in v] for k, v in per_seed.items()}}}}

    a = _write(tmp_path, "a.json", doc({"0": [0.2, 0.1], "1": [0.4, 0.3]}))
    b = _write(tmp_path, "b.json", doc({"5": [0.9, 0.2]}))
    out = tmp_path / "m.json"
    assert merge_seeds.main([a, b, "--out", str(out)]) == 0
    v = json.loads(out.read_text())["variants"]["discrete"]
    for j, col in enumerate(([0.2, 0.4, 0.9], [0.1, 0.3, 0.2])):
        m = sum(col) / 3
        se = math.sqrt(sum((x - m) ** 2 for x in col) / 2) / math.sqrt(3)
        assert v["measure"][j] == pytest.approx(m) and v["measure_se"][j] == pytest.approx(se)
        assert v["nmse"][j] == pytest.approx(2 * m) and v["nmse_se"][j] == pytest.approx(2 * se)
    assert list(v["per_seed"]) == ["0", "1", "5"]


@pytest.mark.parametrize("change, field", [
    (lambda d: d.update(scenario="dynamic"), "scenario"),
    (lambda d: d["variants"]["raw"].update(ratios=[0.5]), "variants.raw.ratios"),
    (lambda d: d["variants"]["raw"]["per_seed"].update({"0": [0.0] * 9}), "per_seed and nmse_per_seed"),
    (lambda d: [v[f].update({"1": [0.0] * 9}) for v in d["variants"].values()
                for f in ("per_seed", "nmse_per_seed")], "training seed 1 is also in"),
    (lambda d: d.clear() or d.update(json.loads(HOPPER.read_text())), "expected files of one kind"),
])
def test_alignment_refusals_name_file_and_field_exit_2_and_write_nothing(tmp_path, capsys, change, field):
    doc = json.loads(ALIGNMENT.read_text())
    a = _write(tmp_path, "a.json", _alignment_subset(doc, {0, 1}))
    bad = _alignment_subset(doc, {2})
    change(bad)
    b = _write(tmp_path, "b.json", bad)
    out = tmp_path / "merged.json"
    assert merge_seeds.main([a, b, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and field in err and b in err
    assert not out.exists()
