"""Top-down video to trajectories: render, detect, track, calibrate, smooth, resample, report.

The one call most users need is :func:`video_to_episode`; :func:`render_episode` draws episodes
as video (for tests, benchmarks and for looking at data).
"""

from cilm_data.video.calibration import Calibration
from cilm_data.video.pipeline import VideoConfig, video_to_episode
from cilm_data.video.quality import QualityReport, quality_markdown
from cilm_data.video.render import RenderConfig, render_episode

QUALITY_REPORT_FILE = "quality.md"

__all__ = [
    "QUALITY_REPORT_FILE",
    "Calibration",
    "QualityReport",
    "RenderConfig",
    "VideoConfig",
    "quality_markdown",
    "render_episode",
    "video_to_episode",
]
