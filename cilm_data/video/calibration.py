"""Image to world coordinates: a plane homography from point pairs or from the arena's corners.

A calibration file is JSON in one of two forms (pixels and metres, world origin anywhere)::

    {"image_points": [[u, v], ...], "world_points": [[x, y], ...]}      four or more pairs
    {"arena_corners_px": [[u, v]] * 4, "arena_size_m": [width, height]}

Arena corners are given in the order (-w/2, -h/2), (w/2, -h/2), (w/2, h/2), (-w/2, h/2): bottom
left, bottom right, top right, top left of the arena seen from above, with the world origin at the
arena's centre. Pixel ``(u, v)`` is column ``u``, row ``v``, pixel centres at integers.
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

# A triangle whose area is below this fraction of the squared point spread counts as collinear.
_COLLINEAR_TOLERANCE = 1e-3
# Reprojection RMS error, as a fraction of the world point spread, above which pairs are rejected.
_REPROJECTION_TOLERANCE = 0.01


@dataclass(frozen=True)
class Calibration:
    """A homography between image pixels and world metres on the floor plane.

    Args:
        image_to_world: ``(3, 3)`` homography mapping ``[u, v, 1]`` to ``[x, y, 1]`` up to scale.
        image_points: ``(P, 2)`` the pixel points it was fitted to.
        world_points: ``(P, 2)`` the matching world points, metres.
        reprojection_rms_m: RMS error of the fit on those points, metres.
        source: Where it came from (a file path, or ``"points"``), for the record.
    """

    image_to_world: np.ndarray
    image_points: np.ndarray
    world_points: np.ndarray
    reprojection_rms_m: float
    source: str = "points"

    @classmethod
    def from_points(
        cls, image_points: np.ndarray | list, world_points: np.ndarray | list, source: str = "points"
    ) -> Calibration:
        """Fit the homography to four or more pixel/world pairs, rejecting degenerate sets."""
        image = _as_points(image_points, "image_points", source)
        world = _as_points(world_points, "world_points", source)
        if image.shape != world.shape:
            raise ValueError(
                f"calibration {source}: {len(image)} image points but {len(world)} world points; give one "
                "world point per image point"
            )
        if len(image) < 4:
            raise ValueError(
                f"calibration {source}: a homography needs at least 4 point pairs, got {len(image)}; add "
                "more image/world pairs (e.g. the arena's four corners)"
            )
        for points, name in ((image, "image"), (world, "world")):
            _check_general_position(points, f"calibration {source}: {name} points")
        homography, _ = cv2.findHomography(image, world, method=0)
        if (
            homography is None
            or not np.all(np.isfinite(homography))
            or abs(np.linalg.det(homography)) < 1e-12
        ):
            raise ValueError(f"calibration {source}: the point pairs define no homography; check them")
        rms = float(np.sqrt(np.mean(np.sum((apply_homography(homography, image) - world) ** 2, axis=1))))
        spread = float(np.ptp(world, axis=0).max())
        if rms > _REPROJECTION_TOLERANCE * spread:
            raise ValueError(
                f"calibration {source}: the point pairs do not fit one plane homography (RMS error "
                f"{rms:.3f} m); check that each image point matches its world point and the order"
            )
        return cls(homography, image, world, rms, source)

    @classmethod
    def from_arena_corners(
        cls, corners_px: np.ndarray | list, size_m: tuple[float, float] | list, source: str = "arena corners"
    ) -> Calibration:
        """Calibrate from the arena's four corners in pixels and its size in metres.

        Args:
            corners_px: ``(4, 2)`` pixels of the corners bottom left, bottom right, top right, top left.
            size_m: ``(width, height)`` of the arena, metres; the world origin is its centre.
        """
        size = np.asarray(size_m, dtype=np.float64).reshape(-1)
        if size.shape != (2,) or not np.all(size > 0):
            raise ValueError(f"calibration {source}: arena_size_m must be [width, height] > 0, got {size_m}")
        half_w, half_h = size / 2
        world = np.array([[-half_w, -half_h], [half_w, -half_h], [half_w, half_h], [-half_w, half_h]])
        corners = _as_points(corners_px, "arena_corners_px", source)
        if len(corners) != 4:
            raise ValueError(
                f"calibration {source}: arena_corners_px needs exactly 4 corners, got {len(corners)}"
            )
        return cls.from_points(corners, world, source)

    @classmethod
    def from_file(cls, path: str | Path) -> Calibration:
        """Read a calibration JSON file (either form in the module docstring)."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(
                f"calibration file {path} not found; pass --calibration with a JSON file of image_points "
                "and world_points"
            )
        try:
            values = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(
                f"calibration file {path} is not valid JSON ({err}); fix or regenerate it"
            ) from err
        if not isinstance(values, dict):
            raise ValueError(f"calibration file {path} must hold a JSON object")
        if "image_points" in values and "world_points" in values:
            return cls.from_points(values["image_points"], values["world_points"], str(path))
        if "arena_corners_px" in values and "arena_size_m" in values:
            return cls.from_arena_corners(values["arena_corners_px"], values["arena_size_m"], str(path))
        raise ValueError(
            f"calibration file {path} needs either image_points and world_points, or arena_corners_px and "
            f"arena_size_m; it has {sorted(values)}"
        )

    def to_world(self, pixels: np.ndarray) -> np.ndarray:
        """``(..., 2)`` pixels to ``(..., 2)`` world metres."""
        return apply_homography(self.image_to_world, pixels)

    def to_image(self, world: np.ndarray) -> np.ndarray:
        """``(..., 2)`` world metres to ``(..., 2)`` pixels."""
        return apply_homography(np.linalg.inv(self.image_to_world), world)

    def area_scale(self, pixels: np.ndarray) -> np.ndarray:
        """``(...,)`` square metres of floor per square pixel at ``pixels`` ``(..., 2)``.

        The absolute Jacobian determinant of the homography, which varies over a tilted image.
        """
        h = self.image_to_world
        pixels = np.asarray(pixels, dtype=np.float64)
        w = pixels @ h[2, :2] + h[2, 2]
        # det of the Jacobian of a homography is det(H) / w^3.
        return np.abs(np.linalg.det(h) / w**3)

    def to_dict(self) -> dict[str, Any]:
        return {
            "image_points": self.image_points.tolist(),
            "world_points": self.world_points.tolist(),
            "reprojection_rms_m": self.reprojection_rms_m,
            "source": self.source,
        }


def write_calibration(path: str | Path, image_points: np.ndarray, world_points: np.ndarray) -> Path:
    """Write a calibration file of point pairs (pixels, metres)."""
    path = Path(path)
    values = {
        "image_points": np.asarray(image_points, dtype=np.float64).round(4).tolist(),
        "world_points": np.asarray(world_points, dtype=np.float64).round(6).tolist(),
    }
    path.write_text(json.dumps(values, indent=1))
    return path


def apply_homography(homography: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map ``(..., 2)`` points through a ``(3, 3)`` homography."""
    points = np.asarray(points, dtype=np.float64)
    mapped = points @ homography[:, :2].T + homography[:, 2]
    return mapped[..., :2] / mapped[..., 2:]


def _as_points(values: Any, name: str, source: str) -> np.ndarray:
    try:
        points = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"calibration {source}: {name} must be a list of [a, b] numbers") from err
    if points.ndim != 2 or points.shape[1] != 2 or not np.all(np.isfinite(points)):
        raise ValueError(
            f"calibration {source}: {name} must be a list of finite [a, b] pairs, got shape {points.shape}"
        )
    return points


def _check_general_position(points: np.ndarray, what: str) -> None:
    """Reject point sets that cannot fix a homography: all on one line, or (for 4) three on a line."""
    centred = points - points.mean(axis=0)
    scale = float(np.sum(centred**2)) / len(points)
    if scale == 0:
        raise ValueError(f"{what} are all the same point; give four or more distinct points")
    singular = np.linalg.svd(centred, compute_uv=False)
    if singular[1] < _COLLINEAR_TOLERANCE * singular[0]:
        raise ValueError(f"{what} are collinear; give four or more points not on one line")
    if len(points) == 4:
        for a, b, c in itertools.combinations(range(4), 3):
            u, v = points[b] - points[a], points[c] - points[a]
            if abs(u[0] * v[1] - u[1] * v[0]) / 2 < _COLLINEAR_TOLERANCE * scale:
                raise ValueError(
                    f"{what} {a}, {b} and {c} are collinear; no three of four points may lie on a line"
                )
