"""Robot detection in top-down video: background subtraction, contours and sub-pixel centroids.

The background is estimated from frames spread over the whole video. A plain per-pixel median
would swallow robots that stand still for most of the clip (at their goals, in a queue), so each
pixel takes the mean of the samples closest to the floor colour: a pixel any robot ever uncovers
shows the floor, a static wall or marker is the same in every sample and is kept.

Each frame is compared with the background after matching its brightness (per-channel gain from a
sparse median); the largest channel difference, box-blurred against noise, is thresholded (at half
resolution when robots are large enough); every outer contour of plausible size is a blob. Its
centre is measured at full resolution as the centroid of each pixel's estimated coverage by the
robot (see :func:`_coverage_centroid`), which gives sub-pixel centres from anti-aliased edges and
ignores compression halos. Blobs larger than one robot keep their full-resolution outline so the
tracker can split touching robots.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numba
import numpy as np
from tqdm import tqdm

from cilm_data.video.calibration import Calibration

# Brightness is matched on every 16th pixel of every 16th row: robots barely move its median.
_GAIN_STRIDE = 16
# Blobs above this many robots' expected area keep their outline for splitting.
_LARGE_BLOB = 1.3
# Videos longer than this many times the background samples are sought rather than read through.
_SEEK_FACTOR = 10
_COARSE_MIN_RADIUS_PX = 8.0
_EVERYWHERE = np.zeros((0, 0), np.uint8)


@dataclass(frozen=True)
class DetectorConfig:
    """How robots are found in frames.

    Args:
        threshold: Foreground threshold on the blurred largest channel difference from the
            background, grey levels; None estimates it from the video's noise.
        background_frames: Frames sampled over the video for the background.
        floor_tolerance: A background sample counts as floor when it is within this many grey levels
            of the sample closest to the floor colour.
        blur_px: Box-blur size of the difference image before thresholding, pixels (1: none).
        min_area_fraction: Blobs below this fraction of a robot's expected area are noise.
        normalise_brightness: Match each frame's brightness to the background first.
        coarse: Find blobs at half resolution when every robot is at least 8 pixels in radius.
    """

    threshold: float | None = None
    background_frames: int = 15
    floor_tolerance: float = 30.0
    blur_px: int = 3
    min_area_fraction: float = 0.3
    normalise_brightness: bool = True
    coarse: bool = True

    def __post_init__(self) -> None:
        if self.threshold is not None and not 0 < self.threshold < 255:
            raise ValueError(f"detector threshold must be in (0, 255) grey levels, got {self.threshold}")
        if self.background_frames < 1 or self.blur_px < 1 or self.blur_px % 2 == 0:
            raise ValueError("background_frames must be >= 1 and blur_px an odd number >= 1")
        if not 0 < self.min_area_fraction < 1 or self.floor_tolerance <= 0:
            raise ValueError("min_area_fraction must be in (0, 1) and floor_tolerance > 0")


@dataclass(frozen=True)
class VideoInfo:
    """What the container says about a video.

    Args:
        path: The file.
        fps: Frame rate.
        n_frames: Frame count in the header, or counted when it has none (decoding may yield fewer).
        width_px: Frame width.
        height_px: Frame height.
    """

    path: Path
    fps: float
    n_frames: int
    width_px: int
    height_px: int


@dataclass
class Blobs:
    """The blobs found in one frame.

    Args:
        centres_px: ``(m, 2)`` float64 sub-pixel centres ``(u, v)``.
        areas_px: ``(m,)`` contour areas, square pixels.
        colours_bgr: ``(m, 3)`` float32 mean colour inside each blob.
        contours: Outline ``(P, 2)`` pixels of each blob larger than one robot, keyed by blob index.
    """

    centres_px: np.ndarray
    areas_px: np.ndarray
    colours_bgr: np.ndarray
    contours: dict[int, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.areas_px)


@dataclass
class VideoDetections:
    """Blobs of every decoded frame of a video.

    Args:
        info: The video.
        frames: One :class:`Blobs` per decoded frame.
        background: ``(H, W, 3)`` uint8 the estimated background.
        threshold: The foreground threshold used, grey levels.
        area_factor: One robot's measured blob area over its geometric area.
    """

    info: VideoInfo
    frames: list[Blobs]
    background: np.ndarray
    threshold: float
    area_factor: float


def probe_video(path: str | Path) -> VideoInfo:
    """Open ``path`` and read its header and first frame, with one clear error if it is not a video."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"video {path} not found; check the path")
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise ValueError(
                f"cannot read video {path}: OpenCV cannot open it (empty, damaged or not a video); give "
                "an mp4 or avi file with frames"
            )
        ok, frame = capture.read()
        if not ok or frame is None:
            raise ValueError(f"cannot read video {path}: it has no frames OpenCV can decode; check the file")
        fps = float(capture.get(cv2.CAP_PROP_FPS))
        if not fps > 0:
            raise ValueError(f"video {path} does not state its frame rate; re-encode it with one")
        n_frames = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        if n_frames <= 0:
            # No count in the header (some streams): count by decoding.
            n_frames = 1
            while capture.grab():
                n_frames += 1
        return VideoInfo(path, fps, n_frames, frame.shape[1], frame.shape[0])
    finally:
        capture.release()


def read_frames(path: str | Path) -> Iterator[np.ndarray]:
    """Decode ``path`` frame by frame (BGR)."""
    capture = cv2.VideoCapture(str(path))
    try:
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            yield frame
    finally:
        capture.release()


def sample_frames(info: VideoInfo, count: int) -> list[np.ndarray]:
    """About ``count`` frames spread evenly over the video.

    Short videos are read through (only grabbing the frames in between); long ones are sought,
    which decodes from the previous key frame only. Exact indices do not matter here.
    """
    wanted = np.unique(np.linspace(0, info.n_frames - 1, min(count, info.n_frames)).round().astype(int))
    capture = cv2.VideoCapture(str(info.path))
    frames = []
    try:
        if info.n_frames <= _SEEK_FACTOR * len(wanted):
            chosen = set(wanted.tolist())
            index = 0
            while capture.grab():
                if index in chosen:
                    ok, frame = capture.retrieve()
                    if ok:
                        frames.append(frame)
                index += 1
        else:
            for index in wanted:
                capture.set(cv2.CAP_PROP_POS_FRAMES, float(index))
                ok, frame = capture.read()
                if ok:
                    frames.append(frame)
    finally:
        capture.release()
    return frames


def max_channel_difference(frame: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``(H, W)`` uint8 the largest of the per-channel absolute differences of two BGR images."""
    difference = cv2.absdiff(frame, reference)
    return np.maximum(np.maximum(difference[..., 0], difference[..., 1]), difference[..., 2])


def channel_medians(frame: np.ndarray) -> np.ndarray:
    """``(3,)`` per-channel median of a sparse grid of pixels: the floor's colour under the current light."""
    return np.median(frame[::_GAIN_STRIDE, ::_GAIN_STRIDE].reshape(-1, 3), axis=0).astype(np.float64)


def estimate_background(samples: list[np.ndarray], floor_tolerance: float) -> np.ndarray:
    """``(H, W, 3)`` uint8 background from frames spread over the video (see the module docstring)."""
    floor = np.median([channel_medians(s) for s in samples], axis=0)
    matched = [_match_brightness(s, floor) for s in samples]
    floor_image = np.full_like(samples[0], np.round(floor).astype(np.uint8))
    distance = np.stack([max_channel_difference(s, floor_image) for s in matched])
    limit = (distance.min(axis=0).astype(np.int16) + round(floor_tolerance)).clip(0, 255).astype(np.uint8)
    total = np.zeros(samples[0].shape, np.float32)
    count = np.zeros(samples[0].shape[:2], np.float32)
    for sample, sample_distance in zip(matched, distance, strict=True):
        floor_like = cv2.compare(sample_distance, limit, cv2.CMP_LE)
        cv2.accumulate(sample, total, mask=floor_like)
        cv2.accumulate(floor_like, count, mask=floor_like)
    # ``count`` accumulated 255 per floor-like sample.
    return np.round(total * (255.0 / count)[..., None]).astype(np.uint8)


class Detector:
    """Finds robot blobs in frames of one video.

    Blobs are found at half resolution when robots are large enough (``config.coarse``); their
    centres and the outlines of touching robots are always measured at full resolution.

    Args:
        background: ``(H, W, 3)`` uint8 background image.
        calibration: Image-to-world homography (gives each robot's expected size in pixels).
        robot_radius_m: Robot radius, metres.
        threshold: Foreground threshold, grey levels.
        area_factor: Measured blob area of one robot over its geometric area (blur and the
            threshold change it); see :meth:`calibrate_area`.
        config: Detector settings.
    """

    def __init__(
        self,
        background: np.ndarray,
        calibration: Calibration,
        robot_radius_m: float,
        threshold: float,
        area_factor: float = 1.0,
        config: DetectorConfig | None = None,
    ):
        self.config = config or DetectorConfig()
        self.background = background
        self.calibration = calibration
        self.robot_area_m2 = np.pi * robot_radius_m**2
        self.area_factor = area_factor
        self._floor = channel_medians(background)
        height, width = background.shape[:2]
        frame_points = np.array(
            [[0, 0], [width - 1, 0], [0, height - 1], [width - 1, height - 1], [width / 2, height / 2]]
        )
        smallest_radius_px = float(np.sqrt(self.expected_area_px(frame_points).min() / np.pi))
        self.scale = 2 if self.config.coarse and smallest_radius_px >= _COARSE_MIN_RADIUS_PX else 1
        self._coarse_background = self._shrink(background)
        self.threshold = float(threshold)

    @classmethod
    def from_samples(
        cls,
        samples: list[np.ndarray],
        calibration: Calibration,
        robot_radius_m: float,
        config: DetectorConfig | None = None,
    ) -> Detector:
        """A detector whose background, threshold (unless configured) and blob size come from ``samples``."""
        config = config or DetectorConfig()
        background = estimate_background(samples, config.floor_tolerance)
        detector = cls(background, calibration, robot_radius_m, config.threshold or 0.0, config=config)
        if config.threshold is None:
            spread = samples[:: max(1, len(samples) // 5)]
            differences = [detector.coarse_difference(detector.normalise(s)) for s in spread]
            detector.threshold = estimate_threshold(differences)
        detector.calibrate_area(samples)
        return detector

    def expected_area_px(self, pixels: np.ndarray) -> np.ndarray:
        """``(m,)`` blob area of one robot centred at ``pixels`` ``(m, 2)``, full-resolution square pixels."""
        return self.area_factor * self.robot_area_m2 / self.calibration.area_scale(pixels)

    def calibrate_area(self, frames: list[np.ndarray]) -> float:
        """Set :attr:`area_factor` to the median measured/geometric area of the blobs in ``frames``.

        Most blobs are single robots, so the median is one robot's; returns the new factor.
        """
        self.area_factor = 1.0
        ratios = []
        for frame in frames:
            blobs = self.detect(frame)
            ratios.append(blobs.areas_px / self.expected_area_px(blobs.centres_px))
        ratios = np.concatenate(ratios)
        if len(ratios):
            self.area_factor = float(np.median(ratios))
        return self.area_factor

    def normalise(self, frame: np.ndarray) -> np.ndarray:
        """``frame`` with its brightness matched to the background's (when configured)."""
        if frame.shape != self.background.shape:
            raise ValueError(
                f"frame of shape {frame.shape} does not match the background {self.background.shape}"
            )
        return _match_brightness(frame, self._floor) if self.config.normalise_brightness else frame

    def coarse_difference(self, frame: np.ndarray) -> np.ndarray:
        """The blurred largest channel difference from the background at detection resolution."""
        difference = max_channel_difference(self._shrink(frame), self._coarse_background)
        return difference if self.config.blur_px == 1 else cv2.blur(difference, (self.config.blur_px,) * 2)

    def detect(self, frame: np.ndarray) -> Blobs:
        """The blobs of one BGR frame."""
        frame = self.normalise(frame)
        _, mask = cv2.threshold(self.coarse_difference(frame), self.threshold, 255, cv2.THRESH_BINARY)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return _no_blobs()
        s = self.scale
        areas = np.array([cv2.contourArea(c) for c in contours]) * s**2
        rects = np.array([cv2.boundingRect(c) for c in contours]) * s
        expected = self.expected_area_px(rects[:, :2] + rects[:, 2:] / 2)
        keep = np.flatnonzero(areas >= self.config.min_area_fraction * expected)
        if not len(keep):
            return _no_blobs()
        height, width = frame.shape[:2]
        # Full-resolution boxes [x0, y0, x1, y1) a margin wider than each contour.
        margin = s + 1
        boxes = np.stack(
            [
                np.maximum(rects[keep, 0] - margin, 0),
                np.maximum(rects[keep, 1] - margin, 0),
                np.minimum(rects[keep, 0] + rects[keep, 2] + margin, width),
                np.minimum(rects[keep, 1] + rects[keep, 3] + margin, height),
            ],
            axis=1,
        )
        crowded = _overlapping(boxes)
        centres = np.empty((len(keep), 2))
        colours = np.empty((len(keep), 3), np.float32)
        valid = np.ones(len(keep), bool)
        large: dict[int, np.ndarray] = {}
        for row, (index, (x0, y0, x1, y1)) in enumerate(zip(keep, boxes, strict=True)):
            own = (
                self._own_mask(contours[index], (x0, y0), (y1 - y0, x1 - x0)) if crowded[row] else _EVERYWHERE
            )
            valid[row] = _coverage_centroid(
                frame[y0:y1, x0:x1], self.background[y0:y1, x0:x1], own, centres[row], colours[row]
            )
            centres[row] += (x0, y0)
            if valid[row] and areas[index] > _LARGE_BLOB * expected[index]:
                difference = max_channel_difference(frame[y0:y1, x0:x1], self.background[y0:y1, x0:x1])
                large[row] = self._outline(difference, None if own is _EVERYWHERE else own) + (x0, y0)
        if not valid.all():
            renumber = np.cumsum(valid) - 1
            large = {int(renumber[r]): c for r, c in large.items() if valid[r]}
        return Blobs(centres[valid], areas[keep][valid], colours[valid], large)

    def _shrink(self, image: np.ndarray) -> np.ndarray:
        if self.scale == 1:
            return image
        return cv2.resize(image, None, fx=1 / self.scale, fy=1 / self.scale, interpolation=cv2.INTER_AREA)

    def _own_mask(self, contour: np.ndarray, origin: tuple[int, int], shape: tuple[int, int]) -> np.ndarray:
        """The pixels of one blob (its detection contour, widened) in a box that neighbours overlap."""
        own = np.zeros(shape, np.uint8)
        # A coarse pixel c covers full-resolution pixels s c .. s c + s - 1.
        points = contour * self.scale + (self.scale - 1) // 2 - np.array(origin)
        cv2.drawContours(own, [points.astype(np.int32)], -1, 255, -1)
        return cv2.dilate(own, np.ones((2 * self.scale + 1,) * 2, np.uint8))

    def _outline(self, difference: np.ndarray, own: np.ndarray | None) -> np.ndarray:
        """``(P, 2)`` float64 full-resolution outline of the largest blob in a box's difference image."""
        blurred = difference if self.config.blur_px == 1 else cv2.blur(difference, (self.config.blur_px,) * 2)
        _, mask = cv2.threshold(blurred, self.threshold, 255, cv2.THRESH_BINARY)
        if own is not None:
            mask = cv2.bitwise_and(mask, own)
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        if not contours:
            return np.zeros((0, 2))
        return max(contours, key=cv2.contourArea).reshape(-1, 2).astype(np.float64)


@numba.njit(cache=True, nogil=True)
def _coverage_centroid(
    patch: np.ndarray, behind: np.ndarray, own: np.ndarray, centre: np.ndarray, colour: np.ndarray
) -> bool:
    """Sub-pixel centre (into ``centre``, box pixels) and colour (into ``colour``) of the robot in a box.

    ``patch`` and ``behind`` are the box ``(h, w, 3)`` of the frame and of the background; ``own``
    ``(h, w)`` masks the blob's pixels where neighbours overlap the box (``(0, 0)``: every pixel).

    An anti-aliased edge pixel a fraction ``a`` covered shows ``a`` times the robot's contrast
    against what lies behind it (floor, wall or marker), so ``a`` is the pixel's difference over
    that local contrast. Coverage up to a quarter is noise, colour bleeding or a compression halo
    (weight 0), from three quarters on it is interior (weight 1), linear in between. Returns
    whether the box held any robot pixel.
    """
    height, width = patch.shape[0], patch.shape[1]
    masked = own.shape[0] > 0
    difference = np.zeros((height, width), np.float32)
    peak = 0.0
    for y in range(height):
        for x in range(width):
            if masked and own[y, x] == 0:
                continue
            largest = 0.0
            for c in range(3):
                d = abs(float(patch[y, x, c]) - float(behind[y, x, c]))
                largest = max(largest, d)
            difference[y, x] = largest
            peak = max(peak, largest)
    if peak <= 0:
        return False
    total = np.zeros(3)
    count = 0
    for y in range(height):
        for x in range(width):
            if difference[y, x] >= 0.75 * peak:
                for c in range(3):
                    total[c] += patch[y, x, c]
                count += 1
    for c in range(3):
        colour[c] = total[c] / count
    # Where the robot looks like what is behind it the contrast says nothing; fall back on its peak.
    floor = max(0.25 * peak, 1.0)
    mass = sum_x = sum_y = 0.0
    for y in range(height):
        for x in range(width):
            if difference[y, x] <= 0:
                continue
            local = floor
            for c in range(3):
                local = max(local, abs(float(behind[y, x, c]) - colour[c]))
            weight = min(max(2.0 * difference[y, x] / local - 0.5, 0.0), 1.0)
            mass += weight
            sum_x += weight * x
            sum_y += weight * y
    if mass <= 0:
        return False
    centre[0] = sum_x / mass
    centre[1] = sum_y / mass
    return True


def _no_blobs() -> Blobs:
    return Blobs(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3), np.float32))


def _overlapping(boxes: np.ndarray) -> np.ndarray:
    """``(m,)`` whether each ``[x0, y0, x1, y1)`` box overlaps another."""
    x0, y0, x1, y1 = (boxes[:, i : i + 1] for i in range(4))
    overlap = (x0 < x1.T) & (x1 > x0.T) & (y0 < y1.T) & (y1 > y0.T)
    np.fill_diagonal(overlap, False)
    return overlap.any(axis=1)


def estimate_threshold(differences: list[np.ndarray]) -> float:
    """A foreground threshold well above the background's noise, from difference images of samples.

    Robots cover a few per cent of a frame, so the lower percentiles of the (blurred) difference
    describe the noise; the threshold sits many noise widths above them, and at least at 20.
    """
    values = np.concatenate([d[::2, ::2].reshape(-1) for d in differences]).astype(np.float32)
    median, upper = np.percentile(values, [50, 90])
    return float(np.clip(upper + 6 * (upper - median) + 12, 20, 120))


def detect_video(
    path: str | Path,
    calibration: Calibration,
    robot_radius_m: float,
    config: DetectorConfig | None = None,
    progress: bool = True,
) -> VideoDetections:
    """Estimate the background of ``path``, then detect blobs in every frame (two decoding passes)."""
    config = config or DetectorConfig()
    info = probe_video(path)
    samples = sample_frames(info, config.background_frames)
    if not samples:
        raise ValueError(f"video {path} has no frames OpenCV can decode; check the file")
    detector = Detector.from_samples(samples, calibration, robot_radius_m, config)
    frames = [
        detector.detect(frame)
        for frame in tqdm(
            read_frames(path), total=info.n_frames, desc=f"detecting {info.path.name}", disable=not progress
        )
    ]
    return VideoDetections(info, frames, detector.background, detector.threshold, detector.area_factor)


def _match_brightness(frame: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``frame`` scaled per channel so that its floor colour matches ``reference`` ``(3,)``."""
    gain = reference / np.maximum(channel_medians(frame), 1.0)
    if np.all(np.abs(gain - 1) < 0.01):
        return frame
    return cv2.multiply(frame, (*gain, 0.0), dtype=cv2.CV_8U)
