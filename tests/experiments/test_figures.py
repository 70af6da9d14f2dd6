"""experiments/results/figures.py: the robustness plot and the figures copied from runs."""

from __future__ import annotations

import json

from fake_runs import corruption_logs, edit_job, make_job

from experiments.results.collect import collect_runs
from experiments.results.figures import corruption_plot, write_figures


def test_corruption_plot_is_drawn_only_for_the_study(tmp_path):
    runs = collect_runs(corruption_logs(tmp_path / "logs"))
    png = corruption_plot(runs, "val", tmp_path / "fig" / "corruption.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5_000
    clean = collect_runs(make_job(tmp_path / "clean", "job", "mfp", 1, 1.0))
    assert corruption_plot(clean, "val", tmp_path / "none.png") is None
    assert not (tmp_path / "none.png").exists()


def test_write_figures_copies_real_data_curves_first_and_the_latest_scenes(tmp_path):
    runs_dir = tmp_path / "logs"
    synthetic = make_job(runs_dir, "synthetic", "mfp", 1, 1.0)
    real = make_job(runs_dir, "real", "argoverse", 1, 1.0,
                    data={"source": "argoverse", "convention": "argoverse", "ks": [6]})
    for d, content in ((synthetic, b"synthetic"), (real, b"real")):
        (d / "plots").mkdir()
        (d / "plots" / "learning_curves.png").write_bytes(content)
        edit_job(d, metrics_update={"learning_curves": str(d / "plots" / "learning_curves.png")})
    for i in range(2):
        plot = runs_dir / f"plot{i}"
        (plot / "plots").mkdir(parents=True)
        (plot / "plots" / "scenes.png").write_bytes(f"scenes {i}".encode())
        (plot / "metrics.json").write_text(json.dumps(
            {"task": "plot", "status": "ok", "plots": [str(plot / "plots" / "scenes.png")]}))
    figs = write_figures(collect_runs(runs_dir), tmp_path / "figs")
    assert sorted(figs) == ["learning_curves", "scenes"]  # no corruption study: no plot
    assert figs["learning_curves"].read_bytes() == b"real"
    assert figs["scenes"].read_bytes() in (b"scenes 0", b"scenes 1")
