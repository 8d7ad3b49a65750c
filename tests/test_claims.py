"""experiments.claims: the verdict rule on hand-made judgements, comparisons on hand-made
per-seed scores whose probability of improvement is known by counting pairs, and the CLI's
refusals."""

import json

import pytest

from order_jax.experiments import claims


def _curve(dynamic, reduction, ratios=(0.0, 0.3, 0.5, 0.7)):
    """A reproduce-style method entry: per seed, [dynamic row, reduction row] over ratios."""
    seeds = range(len(dynamic[0]))
    return {"ratios": list(ratios), "scenarios": ["dynamic", "reduction"],
            "per_seed_mean": {str(s): [[row[s] for row in dynamic], [row[s] for row in reduction]]
                              for s in seeds}}


def _results():
    # 3 seeds, 4 ratios; rows are per-ratio lists of per-seed scores
    hi, mid, lo = [50.0, 52.0, 54.0], [30.0, 31.0, 32.0], [5.0, 6.0, 7.0]
    order = _curve([hi, hi, hi, hi], [hi, mid, mid, lo])
    # IQL_FA ahead of ORDER at η 0.3 only (every seed), behind elsewhere
    fa = _curve([hi, [60.0, 61.0, 62.0], mid, mid], [hi, lo, lo, lo])
    fz = _curve([hi, lo, lo, lo], [hi, lo, lo, lo])
    r = _curve([mid, mid, [29.0, 40.0, 55.0], mid], [mid, lo, lo, lo])
    fixed = {"methods": {m: {"per_seed_mean": {str(s): [[v[s]]] for s in range(3)}}
                         for m, v in (("order", mid), ("iql_fz", lo), ("iql_fa", lo), ("iql_r", hi))}}
    return {"env": "hopper", "methods": {"order": order, "iql_fa": fa, "iql_fz": fz, "iql_r": r},
            "fixed": fixed, "train_seeds": [0, 1, 2], "preset": "quick"}


def test_verdict_rule():
    assert claims.verdict(["for", "for"]) == "holds"
    assert claims.verdict(["for", "against", "unresolved"]) == "mixed"
    assert claims.verdict(["against", "unresolved"]) == "does not hold"
    assert claims.verdict(["for", "unresolved"]) == "unresolved"
    assert claims.verdict([]) == "not measured"


def test_compare_counts_pairs():
    # every x above every y: P = 1, and no resample can change that
    c = claims.compare([3.0, 4.0, 5.0], [1.0, 2.0], reps=2000)
    assert (c["p"], c["p_low"], c["p_high"], c["judged"]) == (1.0, 1.0, 1.0, "for")
    assert c["x_mean"] == 4.0 and c["y_mean"] == 1.5
    # x = [1, 3], y = [2, 2]: pairs (1,2) (1,2) lose, (3,2) (3,2) win -> 2/4
    c = claims.compare([1.0, 3.0], [2.0, 2.0], reps=2000)
    assert c["p"] == 0.5 and c["judged"] == "unresolved"
    c = claims.compare([1.0, 2.0], [5.0, 6.0], reps=2000)
    assert (c["p"], c["judged"]) == (0.0, "against")


def test_judge_on_hand_made_results():
    d = _results()
    best = claims.judge(d, "order_best_dynamic", reps=2000)
    by = {r["comparison"]: r["judged"] for r in best["comparisons"]}
    # ORDER (50-54) against FA (60-62) at 0.3: against; FA 30-32 at 0.5, 0.7: for; FZ always for
    assert by["order > iql_fa, dynamic η 0.3"] == "against"
    assert by["order > iql_fa, dynamic η 0.5"] == "for"
    assert by["order > iql_fz, dynamic η 0.7"] == "for"
    # IQL_R at 0.5 has seeds 29, 40, 55: ORDER's 50, 52, 54 beat 29 and 40, lose to 55 -> 6/9
    r05 = next(r for r in best["comparisons"] if r["comparison"] == "order > iql_r, dynamic η 0.5")
    assert r05["p"] == pytest.approx(6 / 9) and r05["judged"] == "unresolved"
    assert len(best["comparisons"]) == 9 and best["verdict"] == "mixed"  # no iql_r_norew here
    assert claims.judge(d, "fa_ge_fz_dynamic", reps=2000)["verdict"] == "holds"
    # IQL_R is the Y side: ORDER (50-54) and FA (60-62) beat its 30-32 at η 0.3, FZ (5-7) not
    worst = claims.judge(d, "r_worst_dynamic", reps=2000)["comparisons"]
    assert [(r["comparison"], r["judged"]) for r in worst[:3]] == [
        ("order > iql_r, dynamic η 0.3", "for"), ("iql_fz > iql_r, dynamic η 0.3", "against"),
        ("iql_fa > iql_r, dynamic η 0.3", "for")]
    # the fills score alike on the fixed function: one comparison, not two
    fixed = claims.judge(d, "r_good_fixed", reps=2000)
    assert [r["comparison"] for r in fixed["comparisons"]] == ["iql_r > iql_fz = iql_fa, fixed"]
    assert fixed["verdict"] == "holds"
    deg = claims.judge(d, "order_degrades_more_under_reduction", reps=2000)
    assert [r["judged"] for r in deg["comparisons"]] == ["for", "for", "for"]
    assert all(r["paired"] for r in deg["comparisons"])
    # a file without IQL_R cannot judge the IQL_R claims
    del d["methods"]["iql_r"], d["fixed"]["methods"]["iql_r"]
    assert claims.judge(d, "r_worst_dynamic")["verdict"] == "not measured"
    assert claims.judge(d, "r_good_fixed")["verdict"] == "not measured"
    assert claims.judge(d, "saturates_above_40_codes")["verdict"] == "not measured"
    with pytest.raises(ValueError, match="unknown 'best'"):
        claims.judge(d, "best")


def test_more_methods_and_missing_cells():
    d = _results()
    d["methods"]["iql_r_norew"] = d["methods"]["iql_fz"]
    d["fixed"]["methods"]["iql_fa"] = {"per_seed_mean": {str(s): [[v]] for s, v in enumerate([40.0, 41.0, 42.0])}}
    d["fixed"]["methods"]["iql_r_fixed"] = d["fixed"]["methods"]["iql_r"]
    best = claims.judge(d, "order_best_dynamic", etas=(0.5, 0.9), reps=2000)
    labels = [r["comparison"] for r in best["comparisons"]]
    assert "order > iql_r_norew, dynamic η 0.5" in labels and len(labels) == 8
    # η 0.9 is in no curve: its comparisons are listed as not measured and do not count
    assert [r["judged"] for r in best["comparisons"][4:]] == ["not measured"] * 4
    assert best["verdict"] == "unresolved"       # at 0.5: 3 for, IQL_R 6/9 unresolved
    fixed = claims.judge(d, "r_good_fixed", reps=2000)
    assert [(r["comparison"], r["judged"]) for r in fixed["comparisons"]] == [
        ("iql_r > iql_fz, fixed", "for"), ("iql_r > iql_fa, fixed", "for"),
        ("iql_r_fixed > iql_fz, fixed", "for"), ("iql_r_fixed > iql_fa, fixed", "for")]


def test_compare_paired_counts_seeds():
    c = claims.compare_paired([3.0, 1.0, 2.0], [2.0, 0.0, 5.0], reps=2000)   # seeds 0, 1 win
    assert c["p"] == pytest.approx(2 / 3) and c["judged"] == "unresolved" and c["paired"]
    c = claims.compare_paired([2.0, 2.0, 9.0], [1.0, 1.0, 8.0], reps=2000)
    assert (c["p"], c["p_low"], c["p_high"], c["judged"]) == (1.0, 1.0, 1.0, "for")
    assert claims.compare_paired([1.0], [1.0], reps=10)["p"] == 0.5              # a tie: ½
    with pytest.raises(ValueError, match="same seeds"):
        claims.compare_paired([1.0, 2.0], [1.0], reps=10)


def test_report_tables_of_a_claims_file(tmp_path):
    from order_jax.experiments import report

    f = tmp_path / "hopper.json"
    f.write_text(json.dumps(_results()))
    out = tmp_path / "claims.json"
    assert claims.main([f"hopper={f}", "--etas", "0.3,0.5", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    read = lambda path: doc  # noqa: E731  the tables' reader, given the file by hand
    matrix = report.claims_matrix(read).splitlines()
    assert matrix[0] == "| claim | hopper (3 seeds, quick) |"
    assert doc["envs"][0]["iql_updates"] == 20_000           # the quick preset's, not recorded in f
    # a comparison at another IQL budget (reproduce --iql-updates) says so in its column
    f.write_text(json.dumps(dict(_results(), iql_updates=100_000)))
    assert claims.main([f"hopper={f}", "--etas", "0.3,0.5", "--json", str(out)]) == 0
    other = json.loads(out.read_text())
    assert other["envs"][0]["iql_updates"] == 100_000
    assert report.claims_matrix(lambda path: other).splitlines()[0] == (
        "| claim | hopper (3 seeds, quick, 100,000 IQL updates) |")
    assert "| IQL_FA ≥ IQL_FZ under dynamic missing | holds (2 for, 0 against, 0 unresolved) |" in matrix
    assert "| performance saturates above ~40 codes | not measured |" in matrix
    rows = report.claims_comparisons(read).splitlines()
    assert ("| hopper | fa_ge_fz_dynamic | iql_fa > iql_fz, dynamic η 0.5 | 31.0 vs 6.0 | "
            "1.00 [1.00, 1.00] | for |") in rows
    assert len(rows) == 2 + sum(len(c["comparisons"]) for c in doc["envs"][0]["claims"])
    readme = report.readme_claims(read).splitlines()
    assert readme[0].startswith("| the paper's claim (§5) | hopper: verdict (3 training seeds, quick preset) |")
    assert ("| IQL_FA ≥ IQL_FZ under dynamic missing | holds (2 for, 0 against, 0 unresolved) | "
            "IQL_FA > IQL_FZ: 31.0 vs 6.0, 1.00 [1.00, 1.00] |") in readme
    # the fixed function: IQL_R 50 / 52 / 54 against identical fills 5 / 6 / 7, one comparison
    assert any("| IQL_R > IQL_FZ = IQL_FA: 52.0 vs 6.0, 1.00 [1.00, 1.00] |" in r for r in readme)
    with pytest.raises(ValueError, match="walker2d"):
        report.readme_claims(read, env="walker2d")


def test_cli_writes_and_refuses(tmp_path, capsys):
    good = tmp_path / "hopper.json"
    good.write_text(json.dumps(_results()))
    out = tmp_path / "claims.json"
    assert claims.main([f"hopper={good}", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    (env,) = doc["envs"]
    assert [c["claim"] for c in env["claims"]] == list(claims.CLAIMS)
    assert (env["env"], env["file"]) == ("hopper", "hopper.json")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"env": "hopper", "methods": {"order": {"ratios": [0.0], "scenarios": []}}}))
    out2 = tmp_path / "claims2.json"
    assert claims.main([f"hopper={bad}", "--json", str(out2)]) == 2
    assert "bad.json: methods.order lacks per_seed_mean" in capsys.readouterr().err
    assert claims.main([str(good), "--json", str(out2)]) == 2
    assert "expected ENV=FILE" in capsys.readouterr().err
    assert claims.main([f"hopper={good}", f"hopper={good}", "--json", str(out2)]) == 2
    assert "name each environment once" in capsys.readouterr().err
    assert claims.main([f"hopper={good}", "--etas", "0.5,0.9", "--json", str(out2)]) == 2
    assert "--etas: 0.9 in no file's ratios" in capsys.readouterr().err
    assert not out2.exists()
    with pytest.raises(SystemExit) as e:
        claims.main([f"hopper={good}", "--etas", "0.3,x", "--json", str(out2)])
    assert e.value.code == 2 and not out2.exists()


def test_one_sided_and_lower_is_better_comparisons_count_pairs():
    # X above Y on every pair: credibly above, so "not above" is against
    c = claims.compare_not_above([5.0, 6.0, 7.0], [1.0, 2.0, 3.0], reps=2000)
    assert (c["p"], c["judged"], c["one_sided"]) == (1.0, "against", True)
    # x = [1, 3], y = [2, 2]: 2 of 4 pairs won, no credible gain -> for
    c = claims.compare_not_above([1.0, 3.0], [2.0, 2.0], reps=2000)
    assert (c["p"], c["judged"]) == (0.5, "for")
    assert claims.compare_not_above([1.0, 2.0], [5.0, 6.0], reps=2000)["judged"] == "for"
    # errors: X lower on every pair beats Y; the means stay the errors themselves
    c = claims.compare_lower([0.1, 0.2], [0.5, 0.6, 0.7], reps=2000)
    assert (c["p"], c["judged"], c["x_mean"], c["y_mean"]) == (1.0, "for", pytest.approx(0.15), 0.6)
    # x = [0.1, 0.9], y = [0.5]: one of two pairs lower -> ½
    c = claims.compare_lower([0.1, 0.9], [0.5], reps=2000)
    assert (c["p"], c["judged"]) == (0.5, "unresolved")


def _with_codebook_sweep(k80_rows):
    d = _results()
    order = d["methods"]["order"]
    per = order["per_seed_mean"]
    below = lambda v: [[x - 20.0 for x in row] for row in v]   # noqa: E731  every cell 20 lower
    d["methods"]["order_k5"] = dict(order, per_seed_mean={s: below(v) for s, v in per.items()})
    d["methods"]["order_k10"] = dict(order, per_seed_mean={s: below(v) for s, v in per.items()})
    d["methods"]["order_k80"] = dict(order, per_seed_mean={
        s: [[x + k80_rows[int(s)] for x in row] for row in v] for s, v in per.items()})
    d["codebook_size_of"] = {"order": 40, "order_k5": 5, "order_k10": 10, "order_k80": 80}
    return d


def test_saturation_claim_on_a_hand_made_codebook_sweep():
    # K = 80 shifted by -3, 0, +3 on seeds 0, 1, 2: ORDER's seeds differ by 2 and the
    # shifts keep some pairs on each side at every cell, so K = 80 is not credibly above
    d = _with_codebook_sweep([-3.0, 0.0, 3.0])
    sat = claims.judge(d, "saturates_above_40_codes", etas=(0.3, 0.5), reps=2000)
    rows = {r["comparison"]: r for r in sat["comparisons"]}
    assert len(rows) == 2 * 2 * 3                       # scenarios x η x (5, 10, 80)
    assert rows["K=40 > K=5, dynamic η 0.3"]["judged"] == "for"
    assert rows["K=40 > K=10, reduction η 0.5"]["p"] == 1.0
    k80 = rows["K=80 not above K=40, dynamic η 0.5"]
    assert k80["judged"] == "for" and k80["one_sided"]
    # ORDER's seeds at dynamic η 0.5 are 50, 52, 54, K = 80's 47, 52, 57: by counting, K = 80
    # above in (52>50), (57>50), (57>52), (57>54); ties (52, 52) count ½ -> 4.5 / 9
    assert k80["p"] == pytest.approx(4.5 / 9)
    assert sat["verdict"] == "holds"
    # K = 80 ahead on every seed by 30: credibly above -> against, with the rising part for
    d = _with_codebook_sweep([30.0, 30.0, 30.0])
    sat = claims.judge(d, "saturates_above_40_codes", etas=(0.3, 0.5), reps=2000)
    assert sat["verdict"] == "mixed"
    assert {r["judged"] for r in sat["comparisons"] if r["comparison"].startswith("K=80")} == {"against"}
    # a sweep without K = 40 does not measure the claim
    d["codebook_size_of"] = {"order_k5": 5, "order_k80": 80}
    assert claims.judge(d, "saturates_above_40_codes")["verdict"] == "not measured"


def _alignment_file(discrete, continuous, raw, ratios=(0.3, 0.5)):
    def variant(per_seed):
        return {"ratios": list(ratios), "nmse_per_seed": {str(s): list(v) for s, v in enumerate(per_seed)}}
    return {"command": "python -m order_jax.experiments.alignment RUN", "scenario": "dynamic",
            "variants": {"discrete": variant(discrete), "continuous": variant(continuous),
                         "raw": variant(raw)}}


def test_alignment_claim_on_hand_made_errors():
    # discrete below continuous on every seed at both η; against raw level at 0.5
    al = _alignment_file(discrete=[[0.1, 0.2], [0.2, 0.3], [0.15, 0.25]],
                         continuous=[[0.5, 0.6], [0.6, 0.7], [0.55, 0.65]],
                         raw=[[0.3, 0.1], [0.4, 0.4], [0.35, 0.25]])
    res = claims.judge(_results(), "discrete_aligns_better", etas=(0.3, 0.5), alignment=al, reps=2000)
    rows = {r["comparison"]: r for r in res["comparisons"]}
    assert list(rows) == ["discrete < continuous (normalised MSE), dynamic η 0.3",
                          "discrete < raw (normalised MSE), dynamic η 0.3",
                          "discrete < continuous (normalised MSE), dynamic η 0.5",
                          "discrete < raw (normalised MSE), dynamic η 0.5"]
    assert rows["discrete < continuous (normalised MSE), dynamic η 0.5"]["judged"] == "for"
    assert rows["discrete < raw (normalised MSE), dynamic η 0.3"]["p"] == 1.0
    # at 0.5 discrete 0.2, 0.3, 0.25 against raw 0.1, 0.4, 0.25: lower in (0.2<0.4), (0.2<0.25),
    # (0.3<0.4), (0.25<0.4), a tie (0.25, 0.25) ½ -> 4.5 / 9
    raw05 = rows["discrete < raw (normalised MSE), dynamic η 0.5"]
    assert raw05["p"] == pytest.approx(4.5 / 9) and raw05["judged"] == "unresolved"
    assert raw05["x_mean"] == pytest.approx(0.25) and raw05["y_mean"] == pytest.approx(0.25)
    assert res["verdict"] == "unresolved"
    # an η the alignment file lacks is not measured; no file, no comparisons
    res = claims.judge(_results(), "discrete_aligns_better", etas=(0.7,), alignment=al)
    assert [r["judged"] for r in res["comparisons"]] == ["not measured"] * 2
    assert claims.judge(_results(), "discrete_aligns_better")["comparisons"] == []


def test_cli_reads_alignment_files_and_refuses_bad_ones(tmp_path, capsys):
    good = tmp_path / "hopper.json"
    good.write_text(json.dumps(_results()))
    al = tmp_path / "alignment.json"
    al.write_text(json.dumps(_alignment_file([[0.1, 0.1]] * 3, [[0.9, 0.9]] * 3, [[0.8, 0.8]] * 3)))
    out = tmp_path / "claims.json"
    assert claims.main([f"hopper={good}", "--alignment", f"hopper={al}", "--etas", "0.3,0.5",
                        "--json", str(out)]) == 0
    (env,) = json.loads(out.read_text())["envs"]
    aligned = next(c for c in env["claims"] if c["claim"] == "discrete_aligns_better")
    assert aligned["verdict"] == "holds" and len(aligned["comparisons"]) == 4
    assert aligned["from_file"] == "alignment.json"
    from order_jax.experiments import report

    doc = json.loads(out.read_text())
    rows = report.claims_comparisons(lambda path: doc).splitlines()
    assert ("| hopper | discrete_aligns_better | discrete < raw (normalised MSE), dynamic η 0.5 | "
            "0.100 vs 0.800 | 1.00 [1.00, 1.00] | for |") in rows
    out2 = tmp_path / "claims2.json"
    assert claims.main([f"hopper={good}", "--alignment", f"walker2d={al}", "--json", str(out2)]) == 2
    assert "--alignment: walker2d has no result file among hopper" in capsys.readouterr().err
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps({"variants": {"discrete": {"ratios": [0.3], "nmse_per_seed": {"0": []}}}}))
    assert claims.main([f"hopper={good}", "--alignment", f"hopper={broken}", "--json", str(out2)]) == 2
    assert "broken.json: variants.discrete: expected 'ratios' and 'nmse_per_seed'" in capsys.readouterr().err
    (tmp_path / "old.json").write_text(json.dumps({"discrete": {}}))   # the earlier bare layout
    assert claims.main([f"hopper={good}", "--alignment", f"hopper={tmp_path / 'old.json'}",
                        "--json", str(out2)]) == 2
    assert "old.json: variants: expected an alignment file's variants" in capsys.readouterr().err
    assert claims.main([f"hopper={good}", "--alignment", "hopper", "--json", str(out2)]) == 2
    assert "--alignment: expected ENV=FILE (an alignment.json)" in capsys.readouterr().err
    assert not out2.exists()


def test_cli_judges_saturation_on_a_separate_sweep_file(tmp_path, capsys):
    main = tmp_path / "hopper.json"
    main.write_text(json.dumps(_results()))
    sweep = tmp_path / "sweep.json"
    sweep.write_text(json.dumps(dict(_with_codebook_sweep([-3.0, 0.0, 3.0]), train_seeds=[0, 1, 2])))
    out = tmp_path / "claims.json"
    assert claims.main([f"hopper={main}", "--codebook", f"hopper={sweep}", "--etas", "0.3,0.5",
                        "--json", str(out)]) == 0
    (env,) = json.loads(out.read_text())["envs"]
    by = {c["claim"]: c for c in env["claims"]}
    sat = by["saturates_above_40_codes"]
    assert (sat["verdict"], sat["from_file"], sat["train_seeds"]) == ("holds", "sweep.json", [0, 1, 2])
    assert len(sat["comparisons"]) == 12 and "from_file" not in by["order_best_dynamic"]
    from order_jax.experiments import report

    doc = json.loads(out.read_text())
    matrix = report.claims_matrix(lambda path: doc).splitlines()
    assert ("| performance saturates above ~40 codes | holds (12 for, 0 against, 0 unresolved, "
            "from sweep.json, 3 seeds) |") in matrix
    # the main file alone has no sweep: not measured
    assert claims.main([f"hopper={main}", "--json", str(out)]) == 0
    (env,) = json.loads(out.read_text())["envs"]
    assert next(c for c in env["claims"] if c["claim"] == "saturates_above_40_codes")["verdict"] == "not measured"
    out2 = tmp_path / "claims2.json"
    assert claims.main([f"hopper={main}", "--codebook", f"hopper={main}", "--json", str(out2)]) == 2
    assert "hopper.json: codebook_size_of: expected a codebook sweep" in capsys.readouterr().err
    assert claims.main([f"hopper={main}", "--codebook", f"maze2d-umaze={sweep}", "--json", str(out2)]) == 2
    assert "--codebook: maze2d-umaze has no result file among hopper" in capsys.readouterr().err
    assert not out2.exists()


def test_report_claims_tables_read_the_file_they_name(tmp_path):
    """The report's claims tables: the main one reads claims-quick.json, the walker2d table of
    standardised fills its own file; each row names the env of the file read."""
    from order_jax.experiments import report

    docs = {}
    for env in ("hopper", "walker2d"):
        f = tmp_path / f"{env}.json"
        f.write_text(json.dumps(_results()))
        out = tmp_path / f"claims-{env}.json"
        assert claims.main([f"{env}={f}", "--etas", "0.5", "--json", str(out)]) == 0
        docs[env] = json.loads(out.read_text())
    by_path = {str(report.RESULTS / report.CLAIMS_FILE): docs["hopper"],
               str(report.RESULTS / report.CLAIMS_WALKER2D_STD): docs["walker2d"]}
    main_rows = report.TABLES["claims-quick-comparisons"].render(by_path.__getitem__).splitlines()
    std_rows = report.TABLES["claims-quick-walker2d-std"].render(by_path.__getitem__).splitlines()
    body = lambda rows: [r for r in rows[2:] if r.startswith("|")]
    assert body(main_rows) and all(r.startswith("| hopper |") for r in body(main_rows))
    assert body(std_rows) and all(r.startswith("| walker2d |") for r in body(std_rows))
    assert len(body(std_rows)) == len(body(main_rows))
