"""Video tracking: throughput (decoding included) and accuracy under each test condition.

Clips are rendered from physics rollouts (:mod:`cilm_data.video.synthetic`) with known ground
truth; rendering is not timed. Throughput is the whole ``video_to_episode`` call (background,
decoding, detection, tracking, smoothing, resampling) over the clip's frames, best of three.

Run: ``python -m benchmarks.bench_tracking`` (about two minutes on two cores).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from cilm_data.video.pipeline import video_to_episode
from cilm_data.video.render import RenderConfig, render_episode
from cilm_data.video.synthetic import SceneConfig, synthetic_episode

CONDITIONS = {
    "700 x 700, clean": RenderConfig(),
    "camera tilted 20 degrees": RenderConfig(tilt_deg=20),
    "all robots the same colour": RenderConfig(distinct_colours=False),
    "pixel noise (std 12) and blur (1.5 px)": RenderConfig(noise_std=12, blur_sigma_px=1.5),
    "JPEG quality 10 at 320 x 320": RenderConfig(width_px=320, height_px=320, jpeg_quality=10),
}
TEAMS = [
    ("navigation", 6),
    ("navigation", 12),
    ("navigation", 24),
    ("passage", 6),
    ("passage", 12),
    ("passage", 24),
]


def throughput(folder: Path, width: int, height: int, frames: int, repeats: int = 3) -> float:
    """Frames per second of ``video_to_episode`` on a clean clip of 12 navigating robots."""
    truth = synthetic_episode(SceneConfig("navigation", 12, frames, seed=1))
    rendered = render_episode(
        truth, folder / f"speed_{width}x{height}.mp4", RenderConfig(width_px=width, height_px=height)
    )
    best = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        video_to_episode(rendered.video, 12, rendered.calibration, "navigation", progress=False)
        best = min(best, time.perf_counter() - started)
    return rendered.n_frames / best


def accuracy(folder: Path, condition: str, scenario: str, n: int, frames: int) -> dict:
    truth = synthetic_episode(SceneConfig(scenario, n, frames, seed=100 + n))
    rendered = render_episode(truth, folder / f"{scenario}_{n}.mp4", CONDITIONS[condition])
    _, report = video_to_episode(
        rendered.video,
        n,
        rendered.calibration,
        scenario,
        geometry=truth.geometry if truth.geometry.size else None,
        ground_truth=rendered.ground_truth,
        progress=False,
    )
    return report.to_dict()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200, help="frames per accuracy clip (default 200)")
    parser.add_argument(
        "--speed-frames", type=int, default=600, help="frames per throughput clip (default 600)"
    )
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        print(f"### Tracking throughput, 12 robots, {args.speed_frames} frames, decoding included\n")
        print("| video | frames/s | target |\n|---|---|---|")
        print(f"| 700 x 700 mp4 | {throughput(folder, 700, 700, args.speed_frames):.0f} | >= 300 |")
        print(f"| 1280 x 720 mp4 | {throughput(folder, 1280, 720, args.speed_frames):.0f} | |")

        print(f"\n### Tracking accuracy, {args.frames}-frame clips at 20 fps, worst over six teams\n")
        print("| condition | RMSE cm (worst) | IDF1 (worst) | ID switches (sum) | suspected swaps | target |")
        print("|---|---|---|---|---|---|")
        targets = [
            "<= 1 cm, >= 0.99, 0",
            "<= 1 cm, >= 0.99, 0",
            "<= 1 cm, >= 0.99, 0",
            "<= 2 cm, >= 0.99",
            "<= 3 cm, >= 0.97",
        ]
        details = []
        for condition, target in zip(CONDITIONS, targets, strict=True):
            reports = [accuracy(folder, condition, scenario, n, args.frames) for scenario, n in TEAMS]
            details += [(condition, scenario, n, r) for (scenario, n), r in zip(TEAMS, reports, strict=True)]
            print(
                f"| {condition} | {100 * max(r['position_rmse_m'] for r in reports):.2f} | "
                f"{min(r['idf1'] for r in reports):.4f} | {sum(r['id_switches'] for r in reports)} | "
                f"{sum(len(r['suspected_swaps']) for r in reports)} | {target} |"
            )
        print("\n<details><summary>per team</summary>\n")
        print("| condition | scenario | n | RMSE cm | IDF1 | MOTA | ID switches | frames split | missing |")
        print("|---|---|---|---|---|---|---|---|---|")
        for condition, scenario, n, r in details:
            print(
                f"| {condition} | {scenario} | {n} | {100 * r['position_rmse_m']:.2f} | {r['idf1']:.4f} | "
                f"{r['mota']:.4f} | {r['id_switches']} | {len(r['merged_frames'])} | "
                f"{len(r['frames_missing_detections'])} |"
            )
        print("\n</details>")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
