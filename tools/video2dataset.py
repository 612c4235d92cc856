"""``cilm-video2dataset``: convert top-down videos of a robot team into a cilm LeRobot dataset.

Each video becomes one episode. Next to the dataset's own files it writes ``quality.md`` (one
section per video: missing detections, bridged gaps, suspected swaps, speeds; tracking scores when
ground truth is given); the same figures are in the episodes' sidecar metadata.

Example::

    cilm-video2dataset run1.mp4 run2.mp4 --n-robots 12 --calibration arena.json \\
        --scenario navigation --out outputs/data/video_nav12
    cilm-video2dataset pass.mp4 --n-robots 6 --calibration arena.json --scenario passage \\
        --geometry 0.4 0.0 0.7 0.1 --out outputs/data/video_pass6 --ground-truth pass.csv
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tools.cli import run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cilm-video2dataset",
        description="Track robots in top-down videos and write a cilm LeRobot dataset, an episode per video.",
    )
    parser.add_argument(
        "videos", nargs="+", type=Path, metavar="VIDEO", help="top-down video files (mp4, avi)"
    )
    parser.add_argument("--n-robots", type=int, required=True, help="how many robots every video shows")
    parser.add_argument(
        "--calibration",
        type=Path,
        nargs="+",
        required=True,
        metavar="CALIB.json",
        help="image/world point pairs (or arena corners and size): one file for all videos, or one per video",
    )
    parser.add_argument("--scenario", required=True, help="navigation or passage")
    parser.add_argument("--out", type=Path, required=True, help="dataset folder to create")
    parser.add_argument(
        "--fps", type=int, default=20, help="dataset frame rate, at most the videos' (default 20)"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    parser.add_argument(
        "--ground-truth",
        type=Path,
        nargs="+",
        metavar="CSV",
        help="per-video CSV frame,robot_id,x_m,y_m to score tracking",
    )
    parser.add_argument(
        "--geometry",
        type=float,
        nargs="+",
        metavar="M",
        help="passage geometry: GAP_CENTRE_X_M WALL_Y_M GAP_WIDTH_M WALL_THICKNESS_M",
    )
    parser.add_argument(
        "--goals", default="final", help="goal of each robot: final (position) or markers (rings)"
    )
    parser.add_argument("--repo-id", default="local/cilm-video", help="dataset id recorded by lerobot")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)

    def body() -> int:
        from tqdm import tqdm

        from cilm_data.lerobot_io import DatasetInfo, check_output_dir, split_episodes, write_dataset
        from cilm_data.physics import Physics
        from cilm_data.video import QUALITY_REPORT_FILE, quality_markdown, video_to_episode
        from cilm_data.video.detection import probe_video
        from cilm_data.video.goals import check_goal_source
        from cilm_data.video.pipeline import check_geometry, load_calibration
        from cilm_data.video.smoothing import check_fps

        videos = args.videos
        calibration_files = _per_video(args.calibration, videos, "--calibration")
        truths = (
            _per_video(args.ground_truth, videos, "--ground-truth")
            if args.ground_truth
            else [None] * len(videos)
        )
        # Everything that can be checked before the slow part is checked first.
        check_output_dir(args.out, args.overwrite)
        geometry = check_geometry(args.scenario, args.geometry)
        check_goal_source(args.goals)
        if args.n_robots < 1:
            raise ValueError(f"--n-robots must be >= 1, got {args.n_robots}")
        calibrations = {path: load_calibration(path) for path in set(calibration_files)}
        for video in videos:
            check_fps(args.fps, probe_video(video).fps)
        for truth in truths:
            if truth is not None and not truth.is_file():
                raise FileNotFoundError(f"ground-truth file {truth} not found; check --ground-truth")

        episodes, reports = [], []
        for video, calibration, truth in tqdm(
            list(zip(videos, calibration_files, truths, strict=True)), desc="videos", unit="video"
        ):
            episode, report = video_to_episode(
                video,
                args.n_robots,
                calibrations[calibration],
                args.scenario,
                fps=args.fps,
                geometry=geometry,
                ground_truth=truth,
                goals=args.goals,
            )
            episodes.append(episode)
            reports.append(report)
        info = DatasetInfo(
            scenario=args.scenario,
            n_robots=args.n_robots,
            physics=Physics(dt_s=1.0 / args.fps),
            split=split_episodes(len(episodes)),
            source={
                "kind": "video",
                "videos": [str(v) for v in videos],
                "calibration": [str(c) for c in calibration_files],
                "goals": args.goals,
                "quality": [r.summary() for r in reports],
            },
        )
        out = write_dataset(
            episodes, args.out, info, repo_id=args.repo_id, overwrite=args.overwrite, total=len(episodes)
        )
        (out / QUALITY_REPORT_FILE).write_text(quality_markdown(reports))
        print(f"cilm-video2dataset: wrote {len(episodes)} episodes to {out}")
        for report in reports:
            line = (
                f"  {report.video}: {report.n_video_frames} frames, "
                f"{len(report.frames_missing_detections)} with missing detections, "
                f"{len(report.suspected_swaps)} suspected swaps"
            )
            if report.position_rmse_m is not None:
                line += (
                    f", RMSE {100 * report.position_rmse_m:.2f} cm, IDF1 {report.idf1:.4f}, "
                    f"ID switches {report.id_switches}"
                )
            print(line)
        print(f"cilm-video2dataset: quality report {out / QUALITY_REPORT_FILE}")
        return 0

    return run("cilm-video2dataset", body)


def _per_video(values: list[Path], videos: list[Path], flag: str) -> list[Path]:
    """One value per video: a single value is shared, otherwise there must be one for each video."""
    if len(values) == 1:
        return values * len(videos)
    if len(values) != len(videos):
        raise ValueError(
            f"{flag} takes one file for all videos or one per video; got {len(values)} for "
            f"{len(videos)} videos"
        )
    return list(values)


if __name__ == "__main__":
    sys.exit(main())
