"""cilm-experiment table1 at smoke scale: all 24 rows, tables beside the paper's, figures, resume."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest

from cilm_policy.experiment import PAPER_TABLE1, SCENARIO_ROWS, all_rows, run_table1
from tools.experiment import main as experiment_main


@pytest.fixture(scope="module")
def smoke(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("table1")
    run_table1(out, "smoke", progress=False)
    return out


def test_smoke_table_has_every_row_beside_the_paper(smoke: Path) -> None:
    rows = [
        line for line in (smoke / "table1.md").read_text().splitlines() if line.startswith("| navigation")
    ]
    rows += [line for line in (smoke / "table1.md").read_text().splitlines() if line.startswith("| passage")]
    assert len(rows) == len(all_rows()) == len(PAPER_TABLE1) == 24
    assert all("–" not in row for row in rows)
    assert "(0.055)" in (smoke / "table1.md").read_text()
    tex = (smoke / "table1.tex").read_text()
    assert tex.count(r"\\") == 24 + 1 and r"\begin{tabular}" in tex
    for row in all_rows():
        record = json.loads((smoke / "runs" / row.name / "metrics.json").read_text())
        assert "last checkpoint at step 6" in record["evaluations"]["last"]["checkpoint"]
        assert "best checkpoint at step" in record["evaluations"]["best"]["checkpoint"]
        for evaluation in record["evaluations"].values():
            assert set(evaluation["metrics"]) == {f"{row.sigma:g}", "0.25"}
            for metrics in evaluation["metrics"].values():
                assert set(metrics) >= {"L", "E_pos", "F", "n_comp", "collisions_per_episode", "success_rate"}


def test_smoke_figures_are_pictures(smoke: Path) -> None:
    for scenario, n in SCENARIO_ROWS:
        for figure in ("fig2_trajectories", "fig3_curves", "fig4_sigma"):
            image = cv2.imread(str(smoke / "figures" / f"{figure}_{scenario}_n{n}.png"))
            assert image is not None and image.std() > 5


def test_rerun_skips_finished_rows(smoke: Path) -> None:
    stamps = {row: (smoke / "runs" / row.name / "metrics.json").stat().st_mtime_ns for row in all_rows()}
    assert experiment_main(["table1", "--scale", "smoke", "--out", str(smoke)]) == 0
    assert stamps == {
        row: (smoke / "runs" / row.name / "metrics.json").stat().st_mtime_ns for row in all_rows()
    }


def test_rows_without_metrics_are_evaluated_again_without_retraining(smoke: Path) -> None:
    run_dir = smoke / "runs" / all_rows()[0].name
    weights = run_dir / "train" / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"
    trained_at = weights.stat().st_mtime_ns
    (run_dir / "metrics.json").unlink()
    assert experiment_main(["table1", "--scale", "smoke", "--out", str(smoke), "--checkpoint", "last"]) == 0
    assert (run_dir / "metrics.json").exists() and weights.stat().st_mtime_ns == trained_at
    assert "last checkpoint of each run" in (smoke / "table1.md").read_text()


def test_other_scale_in_the_same_folder_is_refused(smoke: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert experiment_main(["table1", "--scale", "quick", "--out", str(smoke)]) == 2
    assert "smoke-scale experiment" in capsys.readouterr().err
