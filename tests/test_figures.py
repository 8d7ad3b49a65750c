"""experiments.figures: figures redrawn from a reproduce results file, with the methods under
their readable names, and a bad file refused before anything is drawn."""

import json

from order_jax import plots
from order_jax.experiments import figures


def _curve(v):
    return {"ratios": [0.0, 0.5], "scenarios": ["dynamic", "reduction"],
            "score_mean": [[v, v / 2], [v, v / 4]], "score_se": [[1.0, 1.0], [1.0, 1.0]]}


def _results(methods):
    return {"env": "hopper", "codebook_size_of": {}, "methods": {m: _curve(10.0 + i)
                                                                 for i, m in enumerate(methods)}}


def test_figures_from_a_results_file(tmp_path, monkeypatch, capsys):
    legends = {}
    real_save = plots.save_figure

    def capture(fig, path, dpi=120):
        legends[path.name] = [[t.get_text() for t in ax.get_legend().get_texts()] for ax in fig.axes]
        return real_save(fig, path, dpi)

    monkeypatch.setattr(plots, "save_figure", capture)
    a = tmp_path / "a.json"
    a.write_text(json.dumps(_results(["oracle", "order", "iql_fa", "iql_fz", "iql_r_norew", "continuous"])))
    b = tmp_path / "b.json"
    b.write_text(json.dumps(_results(["order", "iql_fz"])))
    out = tmp_path / "figs"
    assert figures.main([str(a), str(b), "--out", str(out)]) == 0
    # b has no ablation, so no 6b/c figure of ORDER alone
    assert sorted(p.name for p in out.iterdir()) == ["a-fig4_5.png", "a-fig6bc.png", "b-fig4_5.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in out.iterdir())
    dyn, red = legends["a-fig4_5.png"]
    assert dyn == ["ORDER", "IQL_FA (last value)", "IQL_FZ (zero)", "IQL_R without r_{t-1}"]
    assert legends["a-fig6bc.png"][0] == ["ORDER", "continuous proxy (ablation)"]
    assert len(capsys.readouterr().out.splitlines()) == 3


def test_bad_file_draws_nothing(tmp_path, capsys):
    good = tmp_path / "good.json"
    good.write_text(json.dumps(_results(["order"])))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"env": "hopper", "methods": {"order": {"ratios": [0.0]}}}))
    out = tmp_path / "figs"
    assert figures.main([str(good), str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "bad.json: methods.order lacks scenarios, score_mean, score_se" in err
    assert not out.exists()
    assert figures.main([str(tmp_path / "none.json"), "--out", str(out)]) == 2
    assert "none.json: cannot read" in capsys.readouterr().err


def test_figure_6a_from_alignment_and_tsne_files(tmp_path, monkeypatch):
    """An alignment.json gives the measure figure, a tsne.json the t-SNE panels drawn at the
    file's own points (checked on the scatter offsets), a missing panel titled as such; a
    tsne.json with a row of the wrong length is refused with its field named, nothing drawn."""
    drawn = {}
    real_save = plots.save_figure

    def capture(fig, path, dpi=120):
        drawn[path.name] = [(ax.get_title(), [c.get_offsets().tolist() for c in ax.collections])
                            for ax in fig.axes]
        return real_save(fig, path, dpi)

    monkeypatch.setattr(plots, "save_figure", capture)
    per = {"0": [0.5, 0.6], "1": [0.7, 0.8]}
    variant = lambda name: {"name": name, "ratios": [0.3, 0.7], "measure": [0.2, 0.1], "measure_se": [0.0, 0.0],  # noqa: E731
                            "nmse": [0.6, 0.7], "nmse_se": [0.1, 0.1], "nmse_per_seed": per}
    align = tmp_path / "align.json"
    align.write_text(json.dumps({"scenario": "reduction", "variants": {
        "discrete": variant("code accuracy"), "raw": variant("normalised MSE")}}))
    tsne = tmp_path / "tsne.json"
    pts = {"scenario": "reduction", "source": "generated", "trajectories": 10, "ratios": [0.1, 0.9],
           "panels": {"discrete": [None, {"true": [[0.0, 1.0], [2.0, 3.0]], "proxy": [[4.0, 5.0]]}]}}
    tsne.write_text(json.dumps(pts))
    out = tmp_path / "figs"
    assert figures.main([str(align), str(tsne), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["align-fig6a_measure.png", "tsne-fig6a_tsne.png"]
    panels = drawn["tsne-fig6a_tsne.png"]
    assert panels[0] == ("discrete, η=0.1: no masked steps", [])
    assert panels[1] == ("discrete, η=0.9", [[[0.0, 1.0], [2.0, 3.0]], [[4.0, 5.0]]])
    # the measure figure: code accuracy of the discrete proxy only, the normalised MSE of both
    acc, nmse = drawn["align-fig6a_measure.png"]
    assert len(acc[1]) < len(nmse[1])

    pts["panels"]["raw"] = [None]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(pts))
    out2 = tmp_path / "figs2"
    assert figures.main([str(bad), "--out", str(out2)]) == 2 and not out2.exists()
