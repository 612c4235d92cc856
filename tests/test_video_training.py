"""A dataset converted from top-down video trains with cilm-train exactly like a simulated one."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from synthetic import write_navigation_dataset

from cilm_data.video.render import RenderConfig, render_episode
from cilm_data.video.synthetic import SceneConfig, synthetic_episode
from cilm_policy.modeling_lemurs import LEMURSPolicy
from cilm_policy.training import read_train_log
from tools.train import main as train_main
from tools.video2dataset import main as video2dataset_main

N_ROBOTS = 4


def _features(root: Path) -> dict:
    features = json.loads((root / "meta" / "info.json").read_text())["features"]
    return {key: (value["dtype"], value["shape"]) for key, value in features.items()}


def test_video_dataset_trains_like_a_simulated_one(tmp_path: Path) -> None:
    clips = []
    for seed in range(3):
        truth = synthetic_episode(SceneConfig("navigation", N_ROBOTS, 40, seed=seed))
        clips.append(render_episode(truth, tmp_path / f"clip{seed}.mp4", RenderConfig()))
    video_root = tmp_path / "from_video"
    code = video2dataset_main(
        [
            *(str(c.video) for c in clips),
            "--n-robots", str(N_ROBOTS),
            "--calibration", *(str(c.calibration) for c in clips),
            "--scenario", "navigation",
            "--out", str(video_root),
        ]
    )  # fmt: skip
    assert code == 0
    sim_root = write_navigation_dataset(tmp_path / "from_sim", n_episodes=5, n_robots=N_ROBOTS, n_frames=40)
    assert _features(video_root) == _features(sim_root)

    for root in (video_root, sim_root):
        out = tmp_path / f"run_{root.name}"
        flags = ["--policy.type=lemurs", "--policy.device=cpu", "--policy.k_max=8", "--policy.c_n=1"]
        flags += ["--steps=4", "--batch_size=3", "--log_freq=1", "--eval_freq=0", "--dataset.split=train"]
        assert train_main([f"--dataset.root={root}", f"--output_dir={out}", *flags]) == 0
        losses = [r["loss"] for r in read_train_log(out)]
        assert len(losses) == 4 and all(torch.isfinite(torch.tensor(losses)))
        policy = LEMURSPolicy.from_pretrained(out / "checkpoints" / "last" / "pretrained_model", strict=True)
        assert policy.current_horizon == 8
