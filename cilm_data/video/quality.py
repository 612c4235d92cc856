"""The per-video quality report, and its comparison with ground truth (``motmetrics``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment

from cilm_data.video.render import GROUND_TRUTH_COLUMNS


@dataclass
class QualityReport:
    """How well a video was tracked.

    Args:
        video: The video file.
        n_robots: Team size.
        n_video_frames: Decoded frames.
        video_fps: The video's frame rate.
        fps: The dataset's frame rate.
        init_frame: The frame where identities were set.
        colour_identity: Whether robot colours took part in identification.
        frames_missing_detections: Video frames where at least one robot was not measured.
        bridged_gaps: ``{"robot", "start", "end"}`` (video frames, inclusive) filled by interpolation.
        merged_frames: Video frames where touching robots were split out of one blob.
        suspected_swaps: ``{"frame", "robots"}`` where two robots' identities could have swapped.
        mean_speed_mps: Mean speed over robots and dataset frames.
        max_speed_mps: Largest speed.
        mean_accel_mps2: Mean norm of the estimated acceleration (action).
        max_accel_mps2: Largest norm of the estimated acceleration.
        position_rmse_m: With ground truth: RMS position error over video frames, metres, each track
            matched to one true robot.
        idf1: With ground truth: identity F1 score.
        mota: With ground truth: multiple-object tracking accuracy.
        id_switches: With ground truth: identity switches.
        match_radius_m: With ground truth: a track within this distance of a robot counts as it.
    """

    video: str
    n_robots: int
    n_video_frames: int
    video_fps: float
    fps: float
    init_frame: int
    colour_identity: bool
    frames_missing_detections: list[int] = field(default_factory=list)
    bridged_gaps: list[dict[str, int]] = field(default_factory=list)
    merged_frames: list[int] = field(default_factory=list)
    suspected_swaps: list[dict[str, Any]] = field(default_factory=list)
    mean_speed_mps: float = 0.0
    max_speed_mps: float = 0.0
    mean_accel_mps2: float = 0.0
    max_accel_mps2: float = 0.0
    position_rmse_m: float | None = None
    idf1: float | None = None
    mota: float | None = None
    id_switches: int | None = None
    match_radius_m: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def summary(self) -> dict[str, Any]:
        """The report's figures with frame lists reduced to counts (for dataset-level metadata)."""
        values = self.to_dict()
        for name in ("frames_missing_detections", "bridged_gaps", "merged_frames", "suspected_swaps"):
            values[name] = len(values[name])
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> QualityReport:
        return cls(**values)

    def to_markdown(self) -> str:
        """A section on this video: summary table and the frames worth looking at."""
        gaps = [f"robot {g['robot']} {g['start']}-{g['end']}" for g in self.bridged_gaps]
        swaps = [f"frame {s['frame']} robots {s['robots'][0]}/{s['robots'][1]}" for s in self.suspected_swaps]
        rows = [
            (
                "video frames",
                f"{self.n_video_frames} at {self.video_fps:g} fps -> dataset at {self.fps:g} fps",
            ),
            ("identities set at frame", str(self.init_frame)),
            ("identity from", "colour and motion" if self.colour_identity else "motion"),
            (
                "frames with missing detections",
                f"{len(self.frames_missing_detections)}: {_ranges(self.frames_missing_detections)}",
            ),
            ("bridged gaps (video frames)", f"{len(gaps)}: {_first(gaps)}"),
            (
                "frames with touching robots split",
                f"{len(self.merged_frames)}: {_ranges(self.merged_frames)}",
            ),
            ("suspected swaps", f"{len(swaps)}: {_first(swaps)}"),
            ("speed mean / max", f"{self.mean_speed_mps:.3f} / {self.max_speed_mps:.3f} m/s"),
            ("acceleration mean / max", f"{self.mean_accel_mps2:.3f} / {self.max_accel_mps2:.3f} m/s^2"),
        ]
        if self.position_rmse_m is not None:
            rows += [
                ("position RMSE (ground truth)", f"{100 * self.position_rmse_m:.2f} cm"),
                (
                    "IDF1 / MOTA",
                    f"{self.idf1:.4f} / {self.mota:.4f} (match radius {self.match_radius_m:g} m)",
                ),
                ("ID switches", str(self.id_switches)),
            ]
        table = "\n".join(f"| {name} | {value} |" for name, value in rows)
        return f"### {Path(self.video).name}\n\n| | |\n|---|---|\n{table}\n"


def quality_markdown(reports: list[QualityReport], title: str = "Video tracking quality") -> str:
    """A Markdown page for a dataset: one summary row per video, then a section per video."""
    header = "| episode | video | frames | missing | gaps | split | swaps | RMSE cm | IDF1 | ID switches |"
    lines = [f"# {title}\n", header, "|---|---|---|---|---|---|---|---|---|---|"]
    for index, r in enumerate(reports):
        truth = (
            (f"{100 * r.position_rmse_m:.2f}", f"{r.idf1:.4f}", str(r.id_switches))
            if r.position_rmse_m is not None
            else ("-", "-", "-")
        )
        lines.append(
            f"| {index} | {Path(r.video).name} | {r.n_video_frames} | {len(r.frames_missing_detections)} | "
            f"{len(r.bridged_gaps)} | {len(r.merged_frames)} | {len(r.suspected_swaps)} | "
            f"{' | '.join(truth)} |"
        )
    return "\n".join(lines) + "\n\n" + "\n".join(r.to_markdown() for r in reports)


def read_ground_truth(path: str | Path, n_frames: int, n_robots: int) -> np.ndarray:
    """``(F, n, 2)`` true positions from a CSV ``frame, robot_id, x_m, y_m`` covering every video frame."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ground-truth file {path} not found; check --ground-truth")
    table = pd.read_csv(path)
    missing = [c for c in GROUND_TRUTH_COLUMNS if c not in table.columns]
    if missing:
        raise ValueError(
            f"ground-truth file {path} lacks columns {missing}; it needs {', '.join(GROUND_TRUTH_COLUMNS)}"
        )
    robots = np.unique(table["robot_id"])
    frames = np.unique(table["frame"])
    if len(robots) != n_robots:
        raise ValueError(f"ground-truth file {path} has {len(robots)} robots but --n-robots is {n_robots}")
    if len(frames) != n_frames or len(table) != n_frames * n_robots or frames[0] != 0:
        raise ValueError(
            f"ground-truth file {path} has {len(frames)} frames ({len(table)} rows), but the video has "
            f"{n_frames}; give one row per robot and video frame"
        )
    table = table.sort_values(["frame", "robot_id"])
    return table[["x_m", "y_m"]].to_numpy(np.float64).reshape(n_frames, n_robots, 2)


def compare_with_ground_truth(
    positions_m: np.ndarray, truth_m: np.ndarray, match_radius_m: float
) -> dict[str, Any]:
    """Tracking accuracy against ground truth.

    Args:
        positions_m: ``(F, n, 2)`` tracked positions (track ``j`` in column ``j``).
        truth_m: ``(F, n, 2)`` true positions (robot ``i`` in column ``i``).
        match_radius_m: A track closer than this to a robot in a frame may count as it.

    Returns:
        ``position_rmse_m`` (each track matched to the true robot it follows on average), ``idf1``,
        ``mota`` and ``id_switches`` (``motmetrics``), and ``match_radius_m``.
    """
    import motmetrics

    distance = np.linalg.norm(truth_m[:, :, None, :] - positions_m[:, None, :, :], axis=-1)
    rows, cols = linear_sum_assignment(distance.mean(axis=0))
    matched = distance[:, rows, cols]
    accumulator = motmetrics.MOTAccumulator(auto_id=True)
    ids = list(range(truth_m.shape[1]))
    hypotheses = list(range(positions_m.shape[1]))
    for frame_distance in distance:
        accumulator.update(
            ids, hypotheses, np.where(frame_distance <= match_radius_m, frame_distance, np.nan)
        )
    summary = motmetrics.metrics.create().compute(accumulator, metrics=["idf1", "mota", "num_switches"])
    return {
        "position_rmse_m": float(np.sqrt(np.mean(matched**2))),
        "idf1": float(summary["idf1"].iloc[0]),
        "mota": float(summary["mota"].iloc[0]),
        "id_switches": int(summary["num_switches"].iloc[0]),
        "match_radius_m": match_radius_m,
    }


def _first(items: list[str], limit: int = 20) -> str:
    """The first ``limit`` items, comma-separated; ``"none"`` for none."""
    if not items:
        return "none"
    return ", ".join(items[:limit]) + (" ..." if len(items) > limit else "")


def _ranges(frames: list[int], limit: int = 20) -> str:
    """``[1, 2, 3, 7]`` as ``"1-3, 7"``, the first ``limit`` runs."""
    if not frames:
        return "none"
    runs, start, last = [], frames[0], frames[0]
    for frame in frames[1:]:
        if frame != last + 1:
            runs.append((start, last))
            start = frame
        last = frame
    runs.append((start, last))
    text = ", ".join(f"{a}-{b}" if a != b else str(a) for a, b in runs[:limit])
    return text + (" ..." if len(runs) > limit else "")
