"""``cilm-video2dataset`` end to end: a LeRobot dataset from rendered videos, and bad input rejected."""

from __future__ import annotations

import json
import os

import cv2
import numpy as np
import pytest

from cilm_data.lerobot_io import read_dataset
from cilm_data.video import QUALITY_REPORT_FILE
from cilm_data.video.render import RenderConfig, render_episode
from cilm_data.video.synthetic import SceneConfig, synthetic_episode
from tools.video2dataset import main

os.environ.setdefault("HF_HUB_OFFLINE", "1")


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    """Two passage clips of 6 robots: 40 frames at 20 fps, and the same motion at 30 fps."""
    folder = tmp_path_factory.mktemp("videos")
    truth = synthetic_episode(SceneConfig("passage", 6, 40, seed=3))
    at_20 = render_episode(truth, folder / "a.mp4", RenderConfig())
    at_30 = render_episode(truth, folder / "b.mp4", RenderConfig(fps=30, tilt_deg=20))
    return truth, at_20, at_30


def _args(truth, rendered, out, *extra):
    return [
        *(str(r.video) for r in rendered),
        "--n-robots", "6",
        "--calibration", *(str(r.calibration) for r in rendered),
        "--scenario", "passage",
        "--geometry", *(str(g) for g in truth.geometry),
        "--out", str(out),
        *extra,
    ]  # fmt: skip


def test_videos_become_a_lerobot_dataset_with_a_quality_report(videos, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    truth, at_20, at_30 = videos
    out = tmp_path / "dataset"
    truths = ["--ground-truth", str(at_20.ground_truth), str(at_30.ground_truth)]
    assert main(_args(truth, [at_20, at_30], out, *truths)) == 0

    dataset = read_dataset(out)
    assert dataset.info.physics.dt_s == pytest.approx(0.05)
    assert dataset.info.source["kind"] == "video"
    assert dataset.info.scenario == "passage" and dataset.info.n_robots == 6
    assert [ep.n_frames for ep in dataset.episodes] == [40, 39]  # 59 frames at 30 fps last 1.93 s
    for episode in dataset.episodes:
        np.testing.assert_allclose(episode.geometry, truth.geometry)
        quality = episode.metadata["quality"]
        assert episode.metadata["source"] == "video"
        assert quality["position_rmse_m"] < 0.01 and quality["id_switches"] == 0
    report = (out / QUALITY_REPORT_FILE).read_text()
    assert "a.mp4" in report and "b.mp4" in report and "ID switches" in report
    assert len(json.loads((out / "meta" / "cilm.json").read_text())["source"]["quality"]) == 2

    frames = LeRobotDataset("local/cilm-video", root=out, delta_timestamps={"observation.state": [0.0, 0.05]})
    assert tuple(frames[0]["observation.state"].shape) == (2, 6, 4)


def test_overwrite_replaces_an_existing_dataset(videos, tmp_path):
    truth, at_20, _ = videos
    out = tmp_path / "dataset"
    out.mkdir()
    (out / "old.txt").write_text("old")
    assert main(_args(truth, [at_20], out, "--overwrite")) == 0
    assert not (out / "old.txt").exists()
    assert len(read_dataset(out).episodes) == 1


def _unreadable(tmp_path):
    path = tmp_path / "broken.mp4"
    path.write_text("not a video")
    return path


def _empty(tmp_path):
    path = tmp_path / "empty.mp4"
    cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 20, (64, 64)).release()
    return path


def _collinear(tmp_path):
    path = tmp_path / "line.json"
    line = [[0, 0], [100, 0], [200, 0], [300, 0]]
    path.write_text(json.dumps({"image_points": line, "world_points": [[0, 0], [1, 0], [1, 1], [0, 1]]}))
    return path


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("unreadable video", "cannot read video"),
        ("empty video", "cannot read video"),
        ("missing calibration", "calibration file"),
        ("collinear calibration", "collinear"),
        ("too many robots", "shows 7 separate robots"),
        ("fps above the video's", "at most 20"),
        ("existing output", "--overwrite"),
        ("passage without geometry", "needs --geometry"),
    ],
)
def test_bad_input_is_one_line_on_stderr_exit_2_and_no_dataset(videos, tmp_path, capsys, case, message):
    truth, at_20, _ = videos
    out = tmp_path / "dataset"
    args = _args(truth, [at_20], out)
    if case == "unreadable video":
        args[0] = str(_unreadable(tmp_path))
    elif case == "empty video":
        args[0] = str(_empty(tmp_path))
    elif case == "missing calibration":
        args[args.index("--calibration") + 1] = str(tmp_path / "absent.json")
    elif case == "collinear calibration":
        args[args.index("--calibration") + 1] = str(_collinear(tmp_path))
    elif case == "too many robots":
        args[args.index("--n-robots") + 1] = "7"
    elif case == "fps above the video's":
        args += ["--fps", "25"]
    elif case == "existing output":
        out.mkdir()
        (out / "keep.txt").write_text("mine")
    elif case == "passage without geometry":
        start = args.index("--geometry")
        del args[start : start + 5]
    assert main(args) == 2
    last_line = capsys.readouterr().err.strip().splitlines()[-1]
    assert last_line.startswith("cilm-video2dataset: error:") and message in last_line
    if case == "existing output":
        assert (out / "keep.txt").read_text() == "mine"
    else:
        assert not out.exists()
    assert not list(tmp_path.glob(".dataset.partial-*"))
