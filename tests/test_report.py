"""order_jax.experiments.report: the docs' tables match their result files; a table is
rendered from hand-made files with hand-checked numbers; --check fails on a drifted table or
missing markers; --write fixes them; a missing result file is a one-line error, exit 2; no
doc or result file names a path on the machine that made it."""

import json
import re
import shutil
from pathlib import Path

import pytest

from order_jax.experiments import report


def test_every_docs_table_matches_its_result_files(capsys):
    assert report.main(["--check"]) == 0, capsys.readouterr().out
    out = capsys.readouterr().out
    assert f"{len(report.TABLES)} of {len(report.TABLES)} tables match" in out


#: absolute paths of a development machine's home or work folders, and the workplace's shared
#: folder beside the checkout: a committed file that names one cites something outside the repo.
LOCAL_PATH = re.compile(r"(?<![\w.~])/(?:work|home|root|Users)/|\.\./shared/")


def test_no_doc_or_result_file_names_a_machine_local_path():
    root = Path(__file__).resolve().parents[1]
    files = [root / "README.md", *sorted((root / "docs").rglob("*.md")),
             *sorted((root / "docs" / "results").glob("*.json")),
             *sorted((root / "docs" / "results").glob("*.csv"))]
    assert len(files) > 20
    hits = [f"{f.relative_to(root)}: {m.group(0)}" for f in files
            for m in LOCAL_PATH.finditer(f.read_text(encoding="utf-8"))]
    assert not hits, hits
    # the pattern itself: it flags these and not a repo-relative or a scratch path
    assert LOCAL_PATH.search('"--out /work/dev/x.json"') and LOCAL_PATH.search("see ../shared/DESIGN.md")
    assert not LOCAL_PATH.search("--out docs/results/x.json --tmp /tmp/extra runs/work/a")


def _root(tmp_path, bench):
    """A checkout with only docs/EVAL.md (the bench-eval table's markers) and its file."""
    (tmp_path / "docs" / "results").mkdir(parents=True)
    (tmp_path / "docs" / "results" / "bench_eval.json").write_text(json.dumps(bench))
    (tmp_path / "docs" / "EVAL.md").write_text(
        "# eval\n\ntext\n\n<!-- report:bench-eval -->\n| old |\n|---|\n<!-- /report:bench-eval -->\n\nmore\n")
    return tmp_path


BENCH = {"devices": 2, "block_rows": 64, "batch": 512, "cores": 2,
         "env_steps_per_s": {"mjx_sweep": [3000.0, 1000.0, 2000.0], "mujoco_batch": [4000.0, 5000.0],
                             "one_at_a_time": 1000.0},
         "load": {"mjx_sweep": [1.0, 3.5], "mujoco_batch": [2.0, 2.0], "one_at_a_time": 1.25}}


def test_a_table_from_hand_made_files_check_then_write(tmp_path, capsys):
    root = _root(tmp_path, BENCH)
    assert report.main(["bench-eval", "--root", str(root), "--check"]) == 1
    assert "differs from its result files" in capsys.readouterr().out
    assert report.main(["bench-eval", "--root", str(root), "--write"]) == 0
    text = (root / "docs" / "EVAL.md").read_text()
    assert text.startswith("# eval\n\ntext\n\n<!-- report:bench-eval -->\n| peer |") and text.endswith(
        "<!-- /report:bench-eval -->\n\nmore\n")
    rows = [line.split(" | ") for line in text.splitlines() if line.startswith("| m") or line.startswith("| one")]
    # medians by hand: sweep 2000, batch 4500, one-at-a-time 1000; best = the max
    assert rows[0][1:] == ["512", "2,000", "3,000", "1.0–3.5", "1.00 |"]
    assert rows[1][1:] == ["512", "4,500", "5,000", "2.0–2.0", "0.44 |"]
    assert rows[2][1:] == ["1", "1,000", "1,000", "1.2", "2.00 |"]
    assert report.main(["bench-eval", "--root", str(root), "--check"]) == 0


def test_missing_markers_and_missing_files(tmp_path, capsys):
    root = _root(tmp_path, BENCH)
    doc = root / "docs" / "EVAL.md"
    doc.write_text("# no markers\n")
    assert report.main(["bench-eval", "--root", str(root), "--check"]) == 1
    assert "markers missing" in capsys.readouterr().out
    (root / "docs" / "results" / "bench_eval.json").unlink()
    assert report.main(["bench-eval", "--root", str(root), "--check"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bench_eval.json: result file not found" in err[0]
    (root / "docs" / "results" / "bench_eval.json").write_text("{not json")
    assert report.main(["bench-eval", "--root", str(root)]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    (root / "docs" / "results" / "bench_eval.json").write_text(json.dumps({"devices": 2}))
    assert report.main(["bench-eval", "--root", str(root)]) == 2
    assert "missing field 'env_steps_per_s'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        report.main(["no-such-table"])
    assert e.value.code == 2 and "unknown table" in capsys.readouterr().err


def test_the_physics_table_shows_the_file_rows(tmp_path):
    """Hand-made physics_fidelity file: every row's numbers appear as formatted by hand."""
    shutil.copytree(report.ROOT / "docs", tmp_path / "docs")
    path = tmp_path / "docs" / "results" / "physics_fidelity_hopper.json"
    row = {"physics": {"iterations": 1, "ls_iterations": 4}, "physics_name": "fast", "policy": "stochastic",
           "mean_return": 1234.56, "stderr_return": 7.891, "normalized": 38.5, "mean_length": 512.25,
           "env_steps_per_s": 12345.6}
    path.write_text(json.dumps({"rows": [row]}))
    table = report.render("physics-fidelity", tmp_path)
    assert table.splitlines()[2] == "| 1 / 4 (FAST, hopper's) | stochastic | 1234.6 ± 7.9 | 38.5 | 512.2 | 12,346 |"


def test_the_seed_statistics_table_from_a_hand_made_file(tmp_path):
    """report._seed_stats_table on three seeds per method: the mean by hand, the IQM of three
    seeds is their mean (a quarter of 3 trims none), P(order > method) counted over the 9 seed
    pairs by hand, and the full-state row shows the oracle only."""
    def curve(per_seed):   # [scenario][η] per seed: dynamic η = 0, 0.5; reduction η = 0, 0.5
        return {"ratios": [0.0, 0.5], "scenarios": ["dynamic", "reduction"],
                "per_seed_mean": {str(k): v for k, v in enumerate(per_seed)}}
    doc = {"methods": {
        "oracle": curve([[[40, 0], [40, 0]], [[44, 0], [44, 0]], [[48, 0], [48, 0]]]),
        "order": curve([[[40, 3], [40, 9]], [[44, 4], [44, 9]], [[48, 5], [48, 9]]]),
        "iql_fz": curve([[[30, 1], [30, 1]], [[31, 2], [31, 2]], [[32, 6], [32, 10]]])}}
    path = tmp_path / "r.json"
    path.write_text(json.dumps(doc))
    table = report._seed_stats_table(lambda p: json.loads(open(p).read()), str(path), report.STATS_CELLS)
    rows = {(r[0], r[1]): r for r in ([c.strip() for c in line.strip("|").split("|")]
                                      for line in table.splitlines()[2:])}
    assert set(rows) == {("full state", "oracle"), ("dynamic η = 0.5", "order"), ("dynamic η = 0.5", "iql_fz"),
                         ("reduction η = 0.5", "order"), ("reduction η = 0.5", "iql_fz")}
    assert rows["full state", "oracle"][3].startswith("44.0 [") and rows["full state", "oracle"][5] == ""
    assert rows["dynamic η = 0.5", "iql_fz"][3].startswith("3.0 [") and rows["dynamic η = 0.5", "iql_fz"][4].startswith("3.0 [")
    # order 3, 4, 5 against 1, 2, 6: each beats 1 and 2, none beats 6 -> 6 of 9 pairs
    assert rows["dynamic η = 0.5", "iql_fz"][5].startswith("0.67 [")
    # reduction: 9, 9, 9 against 1, 2, 10 -> 6 of 9 again; order's own row has no P
    assert rows["reduction η = 0.5", "iql_fz"][5].startswith("0.67 [") and rows["reduction η = 0.5", "order"][5] == ""


def test_the_iql_curve_table_from_a_hand_made_file():
    doc = {"members": [{"expectile": 0.7, "beta": 3.0, "seed": s} for s in (0, 1)],
           "curve": [{"step": 10000, "score": [30.0, 32.0], "v_mean": [10.0, 20.0]},
                     {"step": 20000, "score": [41.0, 41.0], "v_mean": [30.0, 30.0]}]}
    lines = report._iql_curve("f.json")(lambda p: doc).splitlines()
    # mean ± s.e. by hand: (30, 32) -> 31.0 ± 1.0; V: mean of 10 and 20
    assert lines == ["| IQL updates | full-state score (2 training seeds) | mean V |", "|---|---|---|",
                     "| 10,000 | 31.0 ± 1.0 | 15.0 |", "| 20,000 | 41.0 ± 0.0 | 30.0 |"]
    doc["members"][1]["beta"] = 10.0
    with pytest.raises(ValueError, match="one \\(expectile, beta\\) setting"):
        report._iql_curve("f.json")(lambda p: doc)


def test_the_input_curves_table_joins_two_hand_made_files_by_step():
    def doc(scores, raw_input=None):
        d = {"members": [{"expectile": 0.7, "beta": 3.0, "seed": s} for s in (0, 1)],
             "curve": [{"step": t, "score": sc, "v_mean": [0.0, 0.0]} for t, sc in scores]}
        return d if raw_input is None else {**d, "raw_input": raw_input}

    files = {"raw.json": doc([(10000, [20.0, 24.0]), (20000, [30.0, 30.0])]),
             "std.json": doc([(10000, [50.0, 60.0]), (20000, [70.0, 66.0]), (30000, [1.0, 1.0])], "standardized")}
    render = report._input_curves({"raw": "raw.json", "standardized": "std.json"})
    lines = render(files.__getitem__).splitlines()
    # steps in both files only; (20, 24) -> 22.0 ± 2.0, (50, 60) -> 55.0 ± 5.0, (70, 66) -> 68.0 ± 2.0
    assert lines == ["| IQL updates | `--raw-input raw` (2 training seeds) | `--raw-input standardized` (2 training seeds) |",
                     "|---|---|---|", "| 10,000 | 22.0 ± 2.0 | 55.0 ± 5.0 |", "| 20,000 | 30.0 ± 0.0 | 68.0 ± 2.0 |"]
    files["std.json"]["raw_input"] = "raw"   # a column must hold what its label says
    with pytest.raises(ValueError, match="std.json: raw_input 'raw', expected 'standardized'"):
        render(files.__getitem__)


def test_the_datasets_table_joins_its_files_under_one_header():
    def ds(env, level, ret):
        return {"env": env, "level": level, "transitions": 1000, "episodes_complete": 2,
                "mean_return": ret, "stderr_return": 1.0, "normalized": 10.0, "recording_wall_s": 5.0,
                "parts": [{"role": level, "checkpoint_step": 7}]}

    ppo_replay = {**ds("hopper", "medium-replay", 60.0),
                  "parts": [{"role": "replay", "checkpoint_step": s, "mean_return": r}
                            for s, r in ((0, 11.25), (102400, 121.0), (204800, 160.75))]}
    by_env = {"hopper": [ds("hopper", "medium", 100.0), ppo_replay],
              "walker2d": [ds("walker2d", "medium", 150.0)],
              "halfcheetah": [ds("halfcheetah", "expert", 200.0),
                              {**ds("halfcheetah", "medium-replay", 50.0),
                               "parts": [{"n": 1000, "replay_steps": [0, 1000]}]}]}
    assert [n.split("-")[1] for n in report.D4RL_SIZE_FILES] == ["hopper", "walker2d", "halfcheetah"]
    files = {n: {"datasets": by_env[n.split("-")[1]]} for n in report.D4RL_SIZE_FILES}
    lines = report.datasets_d4rl_size(lambda p: files[Path(p).name]).splitlines()
    assert len(lines) == 7 and lines[0].startswith("| env | level |") and lines[1].startswith("|---|")
    assert [line.split(" | ")[0:2] for line in lines[2:]] == [
        ["| hopper", "medium"], ["| hopper", "medium-replay"], ["| walker2d", "medium"],
        ["| halfcheetah", "expert"], ["| halfcheetah", "medium-replay"]]
    # a PPO run's replay: its re-recorded checkpoints summed up, first and last part's return
    assert lines[3].endswith("| 3 checkpoints re-recorded, steps 0–204,800: 11.2 to 160.8 |")
    assert lines[6].endswith("| the run's replay, env steps 0–1,000 |")


def test_the_codebook_and_alignment_tables_from_hand_made_files(tmp_path):
    """report.codebook_table rows sorted by K with the default marked, each cell the file's
    mean ± s.e. at that scenario and η, the sweep's runs left out of the methods x η table; report.alignment_table one normalised-MSE row per variant,
    then a row for a variant whose own measure is another, to three decimals; a file without a
    sweep is an error naming the field."""
    def curve(dyn, red):   # score_mean at η 0, 0.3, 0.5, 0.7; s.e. 0.5 everywhere
        return {"ratios": [0.0, 0.3, 0.5, 0.7], "scenarios": ["dynamic", "reduction"],
                "score_mean": [dyn, red], "score_se": [[0.5] * 4, [0.5] * 4]}
    sweep = {"default_codebook_size": 40, "codebook_size_of": {"order": 40, "order_k80": 80, "order_k5": 5},
             "methods": {"order": curve([40, 30, 20, 10], [40, 25, 15, 5]),
                         "order_k5": curve([20, 10, 5, 1], [20, 8, 4, 2]),
                         "order_k80": curve([41, 31, 21, 11], [41, 26, 16, 6])}}
    (tmp_path / "k.json").write_text(json.dumps(sweep))
    read = lambda p: json.loads(open(p).read())
    lines = report.codebook_table(read, str(tmp_path / "k.json")).splitlines()
    assert lines[0] == ("| K | full state | dynamic η=0.3 | dynamic η=0.5 | dynamic η=0.7 | "
                        "reduction η=0.3 | reduction η=0.5 | reduction η=0.7 |")
    assert lines[2] == "| 5 | 20.0 ± 0.5 | 10.0 ± 0.5 | 5.0 ± 0.5 | 1.0 ± 0.5 | 8.0 ± 0.5 | 4.0 ± 0.5 | 2.0 ± 0.5 |"
    assert lines[3].startswith("| 40 (default) | 40.0 ± 0.5 | 30.0 ± 0.5 |")
    assert lines[4].endswith("| 26.0 ± 0.5 | 16.0 ± 0.5 | 6.0 ± 0.5 |") and len(lines) == 5
    # the sweep's extra runs stay out of the methods x η table
    main = report._reproduce_table(read, str(tmp_path / "k.json"), (0.0, 0.5)).splitlines()[2:]
    assert [r.split("|")[2].strip() for r in main] == ["order", "order"]
    (tmp_path / "one.json").write_text(json.dumps(dict(sweep, codebook_size_of={"order": 40})))
    with pytest.raises(ValueError, match="codebook_size_of"):
        report.codebook_table(read, str(tmp_path / "one.json"))

    align = {"variants": {
        "discrete": {"name": "code accuracy", "ratios": [0.3, 0.7], "measure": [0.8, 0.6],
                     "measure_se": [0.01, 0.02], "nmse": [0.1234, 0.25], "nmse_se": [0.001, 0.0026]},
        "raw": {"name": "normalised MSE", "ratios": [0.3, 0.7], "measure": [0.5, 0.9],
                "measure_se": [0.05, 0.04], "nmse": [0.5, 0.9], "nmse_se": [0.05, 0.04]}}}
    (tmp_path / "a.json").write_text(json.dumps(align))
    lines = report.alignment_table(read, str(tmp_path / "a.json")).splitlines()
    assert lines[0] == "| proxy | measure | η=0.3 | η=0.7 |"
    assert lines[2:] == ["| discrete | normalised MSE | 0.123 ± 0.001 | 0.250 ± 0.003 |",
                         "| raw | normalised MSE | 0.500 ± 0.050 | 0.900 ± 0.040 |",
                         "| discrete | code accuracy | 0.800 ± 0.010 | 0.600 ± 0.020 |"]
