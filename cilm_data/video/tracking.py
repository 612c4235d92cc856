"""Multi-robot tracking with ``n`` fixed identities, in world coordinates.

Identities are set in the first frame that shows every robot as its own blob (else in one whose
merged blobs add up to ``n``, split as in step 3), numbered top to bottom and left to right there,
and carried forward to the end and backward to the first frame. Per frame:

1. a constant-velocity Kalman filter predicts each robot (one small batched numpy filter);
2. detections are assigned to robots by :func:`scipy.optimize.linear_sum_assignment` on distance
   (plus colour difference when the robots' colours differ), gated; a blob as large as ``k``
   robots may take up to ``k`` of them;
3. a blob shared by several robots (touching robots) is split by fitting one circle per robot
   to its outline, started from the predictions;
4. robots without a detection coast on the prediction and are left unmeasured, to be bridged by
   the smoother;
5. a suspected swap is flagged when an assignment's swapped alternative is nearly as cheap, and
   when a robot hidden under another reappears and only its motion (not its colour) says which
   of the two it is.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from cilm_data.video.calibration import Calibration
from cilm_data.video.detection import Blobs, VideoDetections

_UNASSIGNED = 1e9
# A blob larger than this many robots' area holds more than one robot.
_MERGED_RATIO = 1.3
_FIT_ITERATIONS = 8


@dataclass(frozen=True)
class TrackerConfig:
    """How detections become tracks.

    Args:
        gate_m: Largest distance from a robot's prediction to its detection, metres; None: twice
            the robot radius. It widens with the prediction's uncertainty while a robot coasts.
        acceleration_noise_mps2: Standard deviation of the acceleration the constant-velocity
            model does not predict, m/s^2.
        measurement_noise_m: Standard deviation of a detected position, metres.
        colour_weight_m: Assignment cost, metres, of a colour difference of 255 grey levels, used
            when the robots' colours differ.
        distinct_colour_levels: Robots count as differently coloured when every two differ by at
            least this many grey levels (Euclidean, BGR).
        swap_margin_m: Flag a suspected swap when exchanging two robots' detections costs less
            than this much more, metres; None: half the robot radius.
        max_gate_m: The gate never widens beyond this, metres.
    """

    gate_m: float | None = None
    acceleration_noise_mps2: float = 3.0
    measurement_noise_m: float = 0.003
    colour_weight_m: float = 0.3
    distinct_colour_levels: float = 40.0
    swap_margin_m: float | None = None
    max_gate_m: float = 1.0

    def __post_init__(self) -> None:
        for name in ("gate_m", "swap_margin_m"):
            value = getattr(self, name)
            if value is not None and not value > 0:
                raise ValueError(f"tracker {name} must be > 0 or None, got {value}")
        if not (self.acceleration_noise_mps2 > 0 and self.measurement_noise_m > 0 and self.max_gate_m > 0):
            raise ValueError("tracker noise levels and max_gate_m must be > 0")
        if self.colour_weight_m < 0 or self.distinct_colour_levels <= 0:
            raise ValueError("colour_weight_m must be >= 0 and distinct_colour_levels > 0")


@dataclass
class Tracks:
    """Robot positions measured in every frame.

    Args:
        positions_m: ``(F, n, 2)`` world positions, metres; NaN where a robot was not measured.
        merged: ``(F, n)`` whether the position came from splitting a blob of touching robots.
        suspected_swaps: ``(frame, robot_a, robot_b)`` for each close call between two robots.
        init_frame: The frame where identities were set.
        colour_identity: Whether colour took part in the assignment.
    """

    positions_m: np.ndarray
    merged: np.ndarray
    suspected_swaps: list[tuple[int, int, int]] = field(default_factory=list)
    init_frame: int = 0
    colour_identity: bool = False

    @property
    def measured(self) -> np.ndarray:
        """``(F, n)`` whether each robot was measured in each frame."""
        return ~np.isnan(self.positions_m[..., 0])


@dataclass
class _FrameBlobs:
    centres_m: np.ndarray
    ratio: np.ndarray
    capacity: np.ndarray
    colours: np.ndarray
    contours_m: dict[int, np.ndarray]


class _ConstantVelocityFilter:
    """Kalman filter of ``n`` independent robots, ``[p, v]`` per axis; both axes share one covariance."""

    def __init__(self, positions: np.ndarray, dt_s: float, config: TrackerConfig):
        n = len(positions)
        self.state = np.concatenate([positions, np.zeros_like(positions)], axis=1)
        self.transition = np.array([[1.0, dt_s], [0.0, 1.0]])
        q = config.acceleration_noise_mps2**2
        self.process = q * np.array([[dt_s**4 / 4, dt_s**3 / 2], [dt_s**3 / 2, dt_s**2]])
        self.measurement_variance = config.measurement_noise_m**2
        self.covariance = np.tile(np.diag([self.measurement_variance, 1.0]), (n, 1, 1))
        self.dt_s = dt_s

    def predict(self) -> np.ndarray:
        self.state[:, :2] += self.state[:, 2:] * self.dt_s
        self.covariance = self.transition @ self.covariance @ self.transition.T + self.process
        return self.state[:, :2].copy()

    def position_std(self) -> np.ndarray:
        return np.sqrt(self.covariance[:, 0, 0])

    def update(self, robots: np.ndarray, positions: np.ndarray) -> None:
        if not len(robots):
            return
        cov = self.covariance[robots]
        gain = cov[:, :, 0] / (cov[:, 0, 0] + self.measurement_variance)[:, None]
        innovation = positions - self.state[robots, :2]
        self.state[robots, :2] += gain[:, 0:1] * innovation
        self.state[robots, 2:] += gain[:, 1:2] * innovation
        self.covariance[robots] = cov - gain[:, :, None] * cov[:, 0:1, :]


def track(
    detections: VideoDetections,
    n_robots: int,
    calibration: Calibration,
    robot_radius_m: float,
    config: TrackerConfig | None = None,
) -> Tracks:
    """Track ``n_robots`` robots through a video's detections."""
    config = config or TrackerConfig()
    single_area_m2 = detections.area_factor * np.pi * robot_radius_m**2
    frames = [_to_world(blobs, calibration, single_area_m2) for blobs in detections.frames]
    init = _init_frame(frames, n_robots, detections)
    outline_radius_m = np.sqrt(detections.area_factor) * robot_radius_m
    start, colours = _initial_robots(frames[init], n_robots, outline_radius_m)
    pairwise = np.linalg.norm(colours[:, None] - colours[None], axis=-1) + np.eye(n_robots) * 1e9
    colour_identity = bool(n_robots > 1 and pairwise.min() >= config.distinct_colour_levels)

    n_frames = len(frames)
    positions = np.full((n_frames, n_robots, 2), np.nan)
    merged = np.zeros((n_frames, n_robots), bool)
    positions[init] = start
    swaps: set[tuple[int, int, int]] = set()
    associator = _Associator(
        n_robots, robot_radius_m, outline_radius_m, config, colours if colour_identity else None
    )
    dt_s = 1.0 / detections.info.fps
    for order in (range(init + 1, n_frames), range(init - 1, -1, -1)):
        kalman = _ConstantVelocityFilter(start.copy(), dt_s, config)
        previous: set[tuple[int, int]] = set()
        hidden: dict[int, int] = {}
        for frame in order:
            predicted = kalman.predict()
            measured, shared, close = associator.associate(predicted, kalman.position_std(), frames[frame])
            robots = np.flatnonzero(~np.isnan(measured[:, 0]))
            kalman.update(robots, measured[robots])
            positions[frame] = measured
            merged[frame] = shared
            swaps.update((frame, a, b) for a, b in close - previous)
            previous = close
            reappeared = _follow_hidden(hidden, predicted, measured, 2 * robot_radius_m)
            if not colour_identity:
                swaps.update((frame, min(a, b), max(a, b)) for a, b in reappeared)
    return Tracks(positions, merged, sorted(swaps), init, colour_identity)


def _follow_hidden(
    hidden: dict[int, int], predicted: np.ndarray, measured: np.ndarray, reach_m: float
) -> list[tuple[int, int]]:
    """Update ``hidden`` (robot -> the robot covering it) and return the pairs that separated again.

    A robot that is not measured while a measured robot is within ``reach_m`` of its prediction is
    hidden by it; when it is measured again only the motion model says which of the two it is.
    """
    seen = ~np.isnan(measured[:, 0])
    reappeared = [(robot, other) for robot, other in hidden.items() if seen[robot]]
    for robot, _ in reappeared:
        del hidden[robot]
    visible = np.flatnonzero(seen)
    if len(visible):
        for robot in np.flatnonzero(~seen):
            distance = np.linalg.norm(measured[visible] - predicted[robot], axis=1)
            if distance.min() <= reach_m:
                hidden.setdefault(int(robot), int(visible[np.argmin(distance)]))
    return reappeared


class _Associator:
    def __init__(
        self,
        n_robots: int,
        robot_radius_m: float,
        outline_radius_m: float,
        config: TrackerConfig,
        colours: np.ndarray | None,
    ):
        self.n = n_robots
        self.radius = robot_radius_m
        self.outline_radius = outline_radius_m
        self.gate = config.gate_m if config.gate_m is not None else 2 * robot_radius_m
        self.max_gate = config.max_gate_m
        self.swap_margin = config.swap_margin_m if config.swap_margin_m is not None else robot_radius_m / 2
        self.colour_weight = config.colour_weight_m / 255.0
        self.colours = colours

    def associate(
        self, predicted: np.ndarray, position_std: np.ndarray, blobs: _FrameBlobs
    ) -> tuple[np.ndarray, np.ndarray, set[tuple[int, int]]]:
        """Measured positions ``(n, 2)`` (NaN: none), shared-blob flags ``(n,)``, close pairs."""
        measured = np.full((self.n, 2), np.nan)
        shared = np.zeros(self.n, bool)
        if not len(blobs.capacity):
            return measured, shared, set()
        columns = np.repeat(np.arange(len(blobs.capacity)), blobs.capacity)
        distance = np.linalg.norm(predicted[:, None, :] - blobs.centres_m[None, columns, :], axis=-1)
        cost = distance + self._colour_cost(blobs, columns)
        gate = np.minimum(self.gate + 3 * position_std, self.max_gate)[:, None]
        # A shared blob's centre lies up to a radius away from each robot in it.
        gate = gate + np.where(blobs.capacity[columns] > 1, self.radius, 0.0)[None, :]
        cost = np.where(distance <= gate, cost, _UNASSIGNED)
        rows, cols = linear_sum_assignment(cost)
        valid = cost[rows, cols] < _UNASSIGNED
        robots, blob_of = rows[valid], columns[cols[valid]]
        for blob in np.unique(blob_of):
            members = robots[blob_of == blob]
            if len(members) == 1:
                measured[members[0]] = blobs.centres_m[blob]
            elif blob in blobs.contours_m:
                measured[members] = _fit_circles(
                    blobs.contours_m[blob], predicted[members], self.outline_radius
                )
                shared[members] = True
            else:
                # Too small an outline to split: the robots stay unmeasured and are bridged.
                shared[members] = True
        return measured, shared, self._close_pairs(predicted, measured, robots, blobs)

    def _colour_cost(self, blobs: _FrameBlobs, columns: np.ndarray) -> np.ndarray | float:
        if self.colours is None:
            return 0.0
        difference = np.linalg.norm(self.colours[:, None, :] - blobs.colours[None, columns, :], axis=-1)
        # A shared blob's colour mixes its robots': it says nothing about identity.
        return np.where(blobs.capacity[columns] > 1, 0.0, self.colour_weight * difference)

    def _close_pairs(
        self, predicted: np.ndarray, measured: np.ndarray, robots: np.ndarray, blobs: _FrameBlobs
    ) -> set[tuple[int, int]]:
        robots = robots[~np.isnan(measured[robots, 0])]
        if len(robots) < 2:
            return set()
        cost = np.linalg.norm(predicted[robots, None, :] - measured[None, robots, :], axis=-1)
        if self.colours is not None:
            nearest = np.argmin(
                np.linalg.norm(measured[robots, None] - blobs.centres_m[None], axis=-1), axis=1
            )
            single = blobs.capacity[nearest] == 1
            colour = np.linalg.norm(self.colours[robots, None, :] - blobs.colours[None, nearest, :], axis=-1)
            cost = cost + np.where(single[None, :], self.colour_weight * colour, 0.0)
        own = np.diag(cost)
        margin = cost + cost.T - own[:, None] - own[None, :]
        a, b = np.nonzero(np.triu(margin < self.swap_margin, k=1))
        return {(int(robots[i]), int(robots[j])) for i, j in zip(a, b, strict=True)}


def _to_world(blobs: Blobs, calibration: Calibration, single_area_m2: float) -> _FrameBlobs:
    if not len(blobs):
        return _FrameBlobs(np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64), np.zeros((0, 3)), {})
    ratio = blobs.areas_px * calibration.area_scale(blobs.centres_px) / single_area_m2
    capacity = np.where(ratio < _MERGED_RATIO, 1, np.ceil(ratio - 0.3)).astype(np.int64)
    contours = {i: calibration.to_world(c) for i, c in blobs.contours.items() if capacity[i] > 1}
    return _FrameBlobs(
        calibration.to_world(blobs.centres_px),
        ratio,
        capacity,
        blobs.colours_bgr.astype(np.float64),
        contours,
    )


def _init_frame(frames: list[_FrameBlobs], n_robots: int, detections: VideoDetections) -> int:
    """The first frame showing every robot as its own blob; else one where merged blobs add up to ``n``."""
    singles = np.array([int(np.sum(f.capacity == 1)) for f in frames])
    counts = np.array([int(f.capacity.sum()) for f in frames])
    blobs = np.array([len(f.capacity) for f in frames])
    splittable = np.array([all(i in f.contours_m for i in np.flatnonzero(f.capacity > 1)) for f in frames])
    for candidates in (
        (singles == n_robots) & (blobs == n_robots),
        singles >= n_robots,
        (counts == n_robots) & splittable,
    ):
        if candidates.any():
            return int(np.argmax(candidates))
    raise ValueError(
        f"no frame of video {detections.info.path} shows {n_robots} separate robots (at most "
        f"{singles.max()} separate blobs, {counts.max()} robots counting merged blobs); check --n-robots, "
        "and that every robot moves at some point (a robot that never moves is part of the background)"
    )


def _initial_robots(
    blobs: _FrameBlobs, n_robots: int, outline_radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(n, 2)`` start positions and ``(n, 3)`` colours, numbered top to bottom, left to right.

    From single blobs (with clutter, those closest to one robot's size), or else by splitting
    merged blobs with circles seeded along each blob's long axis.
    """
    singles = np.flatnonzero(blobs.capacity == 1)
    if len(singles) >= n_robots:
        chosen = singles[np.argsort(np.abs(blobs.ratio[singles] - 1), kind="stable")[:n_robots]]
        centres, colours = blobs.centres_m[chosen], blobs.colours[chosen]
    else:
        parts, tints = [], []
        for index, capacity in enumerate(blobs.capacity):
            if capacity == 1:
                parts.append(blobs.centres_m[index : index + 1])
            else:
                outline = blobs.contours_m[index]
                seeds = _seeds_along_axis(outline, int(capacity), outline_radius_m)
                parts.append(_fit_circles(outline, seeds, outline_radius_m))
            tints.append(np.repeat(blobs.colours[index : index + 1], len(parts[-1]), axis=0))
        centres, colours = np.concatenate(parts), np.concatenate(tints)
    order = np.lexsort((centres[:, 0], -centres[:, 1]))
    return centres[order], colours[order]


def _seeds_along_axis(outline_m: np.ndarray, count: int, radius_m: float) -> np.ndarray:
    """``(count, 2)`` points spread along the long axis of an outline, a radius in from its ends."""
    centre = outline_m.mean(axis=0)
    _, _, axes = np.linalg.svd(outline_m - centre, full_matrices=False)
    along = (outline_m - centre) @ axes[0]
    low, high = along.min() + radius_m, along.max() - radius_m
    return centre + np.linspace(low, high, count)[:, None] * axes[0]


def _fit_circles(outline_m: np.ndarray, centres_m: np.ndarray, radius_m: float) -> np.ndarray:
    """``(k, 2)`` centres of ``k`` equal circles fitted to the outline ``(P, 2)`` of their union.

    Each outline point belongs to the circle it lies closest to; centres and the common radius
    (started at ``radius_m``: the outline runs through edge pixels, a little inside the disc) are
    refitted in turn. Points far from every circle (the seam between robots) are ignored.
    """
    centres = centres_m.copy()
    radius = radius_m
    for _ in range(_FIT_ITERATIONS):
        offset = outline_m[:, None, :] - centres[None, :, :]
        distance = np.linalg.norm(offset, axis=-1).clip(min=1e-9)
        residual = np.abs(distance - radius)
        owner = np.argmin(residual, axis=1)
        mine = residual[np.arange(len(outline_m)), owner] < radius / 2
        if mine.sum() < 6 * len(centres):
            break
        for k in range(len(centres)):
            points = mine & (owner == k)
            if points.sum() >= 6:
                centres[k] = np.mean(
                    outline_m[points] - radius * offset[points, k] / distance[points, k, None], axis=0
                )
        radius = float(np.mean(distance[mine, owner[mine]]))
    return centres
