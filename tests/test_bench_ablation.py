"""bench_ablation --out: a sweep stopped inside a run resumes it from its checkpoint, and the resumed run's
record and loss log equal those of a run that was never stopped; a folder made with other settings is
refused."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from btc_model.train import train
from conftest import benchmark

REPO = Path(__file__).resolve().parents[1]
HISTORY_KEYS = ("train_seconds", "resumed_at_step", "commit")


def bench_ablation():
    return benchmark("bench_ablation")  # the sweep's spawned processes unpickle run_variant from it


def losses(log: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(line).items() if k != "seconds"} for line in log.read_text().splitlines()]


@pytest.fixture(scope="module")
def settings(tmp_path_factory) -> dict:
    config = tmp_path_factory.mktemp("config") / "tiny.toml"
    shutil.copy(REPO / "btc_model" / "configs" / "synth_tiny.toml", config)
    bench = bench_ablation()
    # 4 frames: 2 train (one batch, one step an epoch) and 2 held out; 2 epochs, stopped inside the first
    return {"config": str(config), "config_sha256": bench.hashlib.sha256(config.read_bytes()).hexdigest(),
            "frames": 4, "epochs": 2}


@pytest.mark.slow
def test_stopped_run_resumes_to_the_uninterrupted_record(tmp_path, settings):
    bench = bench_ablation()
    whole, ran = bench.sweep(tmp_path / "whole", settings, [0], ["BtcDet_1"], jobs=1, threads=1)
    assert ran == 1 and whole[0]["steps"] == 2 and whole[0]["resumed_at_step"] == 0

    # The same sweep, stopped after its first step: what a killed process leaves is its last checkpoint. The
    # scenes are the first sweep's (kept when complete; writing them again gives the same bytes).
    out = tmp_path / "stopped"
    bench.check_settings(out, settings)
    shutil.copytree(tmp_path / "whole" / "scenes-seed0", out / "scenes-seed0")
    sources = bench.prepare_scenes(out / "scenes-seed0", settings["frames"], 0, 40.96, 1)
    config = bench.variant_config(Path(settings["config"]), "BtcDet_1", settings["epochs"], 0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the sweep's runs: another thread count sums in another order
    try:
        train(config, sources, out / "train" / "BtcDet_1-seed0", max_steps=1, progress=False)
    finally:
        torch.set_num_threads(threads)
    first_step = (out / "train" / "BtcDet_1-seed0" / "log.jsonl").read_text()
    (out / "train" / "BtcDet_1-seed0" / "commit.txt").write_text("0123abc\n")  # as if started at another commit
    resumed, ran = bench.sweep(out, settings, [0], ["BtcDet_1"], jobs=1, threads=1)

    # Resumed, not started over: the stopped run's logged step (its timing too) is still the log's first line.
    assert (out / "train" / "BtcDet_1-seed0" / "log.jsonl").read_text().startswith(first_step)
    assert ran == 1 and resumed[0]["resumed_at_step"] == 1
    assert resumed[0]["commit"] == f"0123abc -> {whole[0]['commit']}"
    assert {k: v for k, v in resumed[0].items() if k not in HISTORY_KEYS} == \
        {k: v for k, v in whole[0].items() if k not in HISTORY_KEYS}
    assert losses(out / "train" / "BtcDet_1-seed0" / "log.jsonl") == \
        losses(tmp_path / "whole" / "train" / "BtcDet_1-seed0" / "log.jsonl")
    final = [torch.load(d / "train" / "BtcDet_1-seed0" / "latest.pt", weights_only=True)["model"]
             for d in (out, tmp_path / "whole")]
    assert final[0].keys() == final[1].keys()
    assert all(torch.equal(final[0][k], final[1][k]) for k in final[0])
    run_dir = sorted(p.name for p in (out / "train" / "BtcDet_1-seed0").iterdir())
    assert run_dir == ["commit.txt", "latest.pt", "log.jsonl"]  # per-epoch checkpoints go once the record is written

    again, ran = bench.sweep(out, settings, [0], ["BtcDet_1"], jobs=1, threads=1)
    assert ran == 0 and again == resumed


def test_folder_made_with_other_settings_is_refused(tmp_path, settings):
    bench = bench_ablation()
    bench.check_settings(tmp_path, settings)
    bench.check_settings(tmp_path, dict(settings))  # the same settings: accepted
    with pytest.raises(SystemExit, match=r"settings\.json: .*\(frames differ\); use another --out"):
        bench.check_settings(tmp_path, {**settings, "frames": 6})
    with pytest.raises(SystemExit, match=r"\(config_sha256 differ\)"):
        bench.check_settings(tmp_path, {**settings, "config_sha256": "0" * 64})

    older = tmp_path / "older"
    (older / "runs").mkdir(parents=True)
    with pytest.raises(SystemExit, match="holds runs but no settings.json"):
        bench.check_settings(older, settings)

    a_file = tmp_path / "notes.txt"
    a_file.write_text("mine\n")
    with pytest.raises(SystemExit, match=r"notes\.txt: is a file, not a folder; give --out a folder"):
        bench.check_settings(a_file, settings)
    assert a_file.read_text() == "mine\n"


def test_demo_takes_none_of_the_sweeps_settings(monkeypatch, capsys):
    from conftest import assert_usage_error

    bench = bench_ablation()
    for extra in (["--frames", "64"], ["--epochs", "4"], ["--variants", "BtcDet_2"], ["--jobs", "1"],
                  ["--threads", "2"], ["--config", "kitti_car"]):
        assert_usage_error(bench.main, ["bench_ablation.py", "--demo", *extra],
                           f"--demo runs the demo's own settings; {extra[0]} belong to the sweep", monkeypatch, capsys)


class _Result:
    """What demo_record reads of an EvalResult: Car moderate APs and the recall groups."""

    def __init__(self, ap: float):
        self.value = ap
        self.extra = {"detection recall (3D IoU)": {"recall@0.7": ap / 200},
                      "proposal recall (3D IoU)": {"recall@0.7": ap / 100}}

    def ap(self, cls, kind, difficulty, recall_points=40):
        return self.value + {"3d": 0, "bev": 20}[kind] + (1 if recall_points == 11 else 0)


def test_demo_sweep_records_each_seed_once_and_reports_both_detectors(tmp_path, monkeypatch, capsys):
    bench = bench_ablation()
    calls = []

    def fake_demo(work, seed, progress, log):
        calls.append(seed)
        work.mkdir(parents=True)
        runs = [bench.VariantRun(v, work / v / "latest.pt", 256, _Result(30.0 + seed + (5 if v == "BtcDet" else 0)),
                                 100.0, 10.0, 1) for v in bench.DEMO_VARIANTS]
        return type("Demo", (), {"runs": runs})()

    monkeypatch.setattr(bench, "run_demo", fake_demo)
    (tmp_path / "demo-seed1").mkdir()  # a demo cut short: timed again from its start
    (tmp_path / "demo-seed1" / "left.txt").write_text("x")
    records, ran = bench.demo_sweep(tmp_path, [0, 1])
    assert ran == 2 and calls == [0, 1] and not (tmp_path / "demo-seed1" / "left.txt").exists()
    by = {(r["variant"], r["seed"]): r for r in records}
    assert by[("BtcDet", 1)]["ap3d_r40"] == 36.0 and by[("BtcDet_1", 1)]["apbev_r40"] == 51.0
    assert by[("BtcDet", 0)]["proposal_recall07"] == 0.35 and by[("BtcDet", 0)]["threads"] == 1 and by[("BtcDet", 0)]["demo_seconds"] >= 0
    again, ran = bench.demo_sweep(tmp_path, [0, 1])
    assert ran == 0 and calls == [0, 1] and again == records
    capsys.readouterr()
    bench.report(records, [0, 1], list(bench.DEMO_VARIANTS), bench.DEMO_METRICS,
                 (bench.DEMO_METRICS[0], bench.DEMO_METRICS[2], bench.DEMO_METRICS[4]))
    text = capsys.readouterr().out
    assert "paired difference BtcDet - BtcDet_1" in text
    assert any(line.split()[:3] == ["3D", "R40", "+5.00"] for line in text.splitlines()), text
