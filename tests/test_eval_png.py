"""The PR-curve figure (matplotlib): its pixels, its JSON source, and the one-line error when matplotlib is
missing."""

from __future__ import annotations

import sys

import numpy as np

from click.testing import CliRunner

from btc_model.evaluation import evaluate, write_json
from btc_model.evaluation.pr_plot import DIFFICULTY_COLORS, curves_from_json, curves_from_result, pr_figure, \
    write_pr_png
from btc_model.viz import save_png
from btc_prep.kitti import Labels
from cli.eval import main as eval_cli


def _perfect_result():
    box = dict(truncated=np.zeros(1), occluded=np.zeros(1, np.int64), alpha=np.zeros(1),
               bbox=np.array([[100.0, 100, 200, 180]]), dimensions=np.array([[1.5, 1.6, 3.9]]),
               location=np.array([[0.0, 1.6, 20]]), rotation_y=np.zeros(1))
    gt = [Labels(names=["Car"], **box)]
    pred = [Labels(names=["Car"], score=np.ones(1), **box)]
    # 45 frames: the 41 recall samples are reached by index, so fewer objects cannot give a full curve.
    return evaluate(gt * 45, pred * 45, classes=("Car", "Cyclist"))


def test_pr_figure(tmp_path):
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgb

    result = _perfect_result()
    write_pr_png(tmp_path / "pr.png", result)
    assert (tmp_path / "pr.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    fig, axes = pr_figure(curves_from_result(result))
    save_png(fig, tmp_path / "same.png")  # drawn: the axes' transforms now hold the saved layout
    image = plt.imread(tmp_path / "same.png")[..., :3]
    assert image.shape == plt.imread(tmp_path / "pr.png")[..., :3].shape
    assert image.shape[:2] == (round(fig.get_figheight() * 100), round(fig.get_figwidth() * 100))
    assert axes.shape == (2, 4)
    # Car is found perfectly: precision 1 at every recall, the hard curve drawn last (on top).
    ax = axes[0, 2]
    disp = ax.transData.transform(np.column_stack([np.linspace(0.1, 0.9, 9), np.full(9, 1.0)]))
    rows, cols = image.shape[0] - 1 - np.floor(disp[:, 1]).astype(int), np.floor(disp[:, 0]).astype(int)
    assert (np.abs(image[rows, cols] - to_rgb(DIFFICULTY_COLORS[2])).max(axis=1) < 0.1).all()
    below = ax.transData.transform([[0.5, 0.5]])[0]
    assert np.allclose(image[image.shape[0] - 1 - int(below[1]), int(below[0])], 1.0, atol=0.02)  # white inside
    assert ax.get_xlabel() == "recall" and ax.get_ylabel() == "precision"
    assert ax.get_legend().get_texts()[0].get_text() == "easy (AP_R40 100.0)"
    assert "not evaluated" in [t.get_text() for t in axes[1, 0].texts]  # no Cyclist detection


def test_curves_from_json_match_the_result(tmp_path):
    result = _perfect_result()
    write_json(tmp_path / "eval.json", result)
    a, b = curves_from_result(result), curves_from_json(tmp_path / "eval.json")
    assert a.classes == b.classes and (a.evaluated == b.evaluated).all()
    np.testing.assert_array_equal(a.precision, b.precision)
    np.testing.assert_array_equal(a.ap_r40, b.ap_r40)
    np.testing.assert_array_equal(a.min_overlaps, b.min_overlaps)


def test_pr_png_without_matplotlib(tmp_path, monkeypatch):
    gt, pred = tmp_path / "gt", tmp_path / "pred"
    gt.mkdir()
    pred.mkdir()
    line = "Car 0.00 0 0.00 100 100 200 180 1.50 1.60 3.90 0.00 1.60 20.00 0.00"
    (gt / "000000.txt").write_text(line + "\n")
    (pred / "000000.txt").write_text(line + " 0.9\n")
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # `import matplotlib` now fails as if not installed
    res = CliRunner().invoke(eval_cli, ["--gt", str(gt), "--pred", str(pred), "--pr-png", str(tmp_path / "pr.png")])
    assert res.exit_code == 1 and "Traceback" not in res.output + res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: {tmp_path / 'pr.png'}: ") and "matplotlib" in last and "btcdet[viz]" in last
    assert not (tmp_path / "pr.png").exists()
    assert "Car AP" not in res.stdout  # refused before evaluating, not after printing the table
