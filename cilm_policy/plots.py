"""The paper's figures as PNG files: trajectories (Fig. 2), training curves (Fig. 3) and noise (Fig. 4).

Figures are drawn on ``matplotlib.figure.Figure`` objects with the Agg canvas, never through
``pyplot``, so that plotting neither changes the caller's matplotlib backend nor needs a display.
Each file is written under a temporary name and renamed into place.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Rectangle

from cilm_data.physics import Physics
from cilm_data.schema import GEOMETRY_NAMES, check_scenario, geometry_dim

if TYPE_CHECKING:
    from cilm_policy.evaluation import EvaluationResult

ArrayLike = np.ndarray | torch.Tensor
_DPI = 120
_MAX_COLUMNS = 4


def _save(figure: Figure, path: Path | str) -> Path:
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"plots are PNG files: give a path ending in .png, got {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(figure)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    figure.savefig(tmp, format="png", dpi=_DPI)
    os.replace(tmp, path)
    return path


def _per_episode(values: ArrayLike | Sequence[Any], name: str, item_ndim: int) -> list[np.ndarray]:
    # One episode's array, a stacked batch of them, or a list of them (lengths may differ).
    if isinstance(values, torch.Tensor):
        array = values.detach().cpu().numpy()
    else:
        try:
            array = np.asarray(values, dtype=np.float64)
        except ValueError:  # a ragged list: episodes of different lengths
            items = [_per_episode(item, name, item_ndim) for item in values]
            if any(len(item) != 1 for item in items):
                raise ValueError(f"each episode's {name} must have {item_ndim} dimensions") from None
            return [item[0] for item in items]
    if array.ndim == item_ndim:
        return [array]
    if array.ndim == item_ndim + 1:
        return list(array)
    raise ValueError(f"{name} must have {item_ndim} or {item_ndim + 1} dimensions, got shape {array.shape}")


def _robot_colours(n_robots: int) -> list[Any]:
    if n_robots <= 10:
        return [colormaps["tab10"](i) for i in range(n_robots)]
    if n_robots <= 20:
        return [colormaps["tab20"](i) for i in range(n_robots)]
    return [colormaps["turbo"](i / (n_robots - 1)) for i in range(n_robots)]


def _draw_passage_wall(axes: Any, geometry: np.ndarray, half_size_m: float) -> None:
    values = dict(zip(GEOMETRY_NAMES["passage"], geometry.tolist(), strict=True))
    gap_x, wall_y = values["gap_centre_x_m"], values["wall_y_m"]
    half_gap, thickness = values["gap_width_m"] / 2, values["wall_thickness_m"]
    bottom = wall_y - thickness / 2
    for left, right in ((-half_size_m, gap_x - half_gap), (gap_x + half_gap, half_size_m)):
        if right > left:
            axes.add_patch(Rectangle((left, bottom), right - left, thickness, color="0.35", zorder=1))


def plot_trajectories(
    expert: ArrayLike | Sequence[ArrayLike],
    predicted: ArrayLike | Sequence[ArrayLike],
    goals: ArrayLike | Sequence[ArrayLike],
    geometry: ArrayLike | Sequence[ArrayLike],
    scenario: str,
    path: Path | str,
    arena_half_size_m: float = Physics.arena_half_size_m,
    title: str | None = None,
) -> Path:
    """Expert against policy trajectories of one or a few episodes, one panel each (the paper's Fig. 2).

    Expert paths are solid with a square at their end, policy paths dashed with a black-edged circle
    at their end; hollow circles mark the starts and crosses the goals; one colour per robot. In
    ``passage`` the wall is drawn with its gap.

    Args:
        expert: Positions ``(K+1, n, 2)`` of one episode, ``(P, K+1, n, 2)`` of ``P``, or a list of
            per-episode arrays (lengths may differ); full states ``(..., 4)`` are accepted too.
        predicted: The policy's positions, same layout as ``expert``.
        goals: ``(n, 2)``, ``(P, n, 2)`` or a list, metres.
        geometry: ``(E,)``, ``(P, E)`` or a list, in the order of ``schema.GEOMETRY_NAMES``.
        scenario: Scenario name.
        path: The PNG file to write.
        arena_half_size_m: Half the side of the square arena drawn, metres.
        title: Figure title.

    Returns:
        ``path``.
    """
    check_scenario(scenario)
    experts = _per_episode(expert, "expert", 3)
    predictions = _per_episode(predicted, "predicted", 3)
    goal_sets = _per_episode(goals, "goals", 2)
    geometries = _per_episode(geometry, "geometry", 1)
    counts = {len(experts), len(predictions), len(goal_sets), len(geometries)}
    if len(counts) != 1:
        raise ValueError(
            f"expert, predicted, goals and geometry give {len(experts)}, {len(predictions)}, "
            f"{len(goal_sets)} and {len(geometries)} episodes: pass the same episodes to each"
        )
    if not experts:
        raise ValueError("no episodes to plot: expert and predicted are empty")
    n_robots = experts[0].shape[1]
    for demo, pred, goal, geom in zip(experts, predictions, goal_sets, geometries, strict=True):
        if demo.shape[1] != n_robots or pred.shape[1] != n_robots or goal.shape != (n_robots, 2):
            raise ValueError(
                f"every episode needs {n_robots} robots in expert, predicted and goals; got shapes "
                f"{demo.shape}, {pred.shape} and {goal.shape}"
            )
        if demo.shape[-1] not in (2, 4) or pred.shape[-1] not in (2, 4):
            raise ValueError(
                f"trajectories end in 2 (positions) or 4 (states), got {demo.shape}, {pred.shape}"
            )
        if geom.shape != (geometry_dim(scenario),):
            raise ValueError(
                f"{scenario} geometry has {geometry_dim(scenario)} values, got shape {geom.shape}"
            )

    n_panels = len(experts)
    columns = min(n_panels, _MAX_COLUMNS)
    rows = math.ceil(n_panels / columns)
    figure = Figure(figsize=(4.2 * columns, 4.2 * rows + 0.6), layout="constrained")
    colours = _robot_colours(n_robots)
    for panel, (demo, pred, goal, geom) in enumerate(
        zip(experts, predictions, goal_sets, geometries, strict=True)
    ):
        axes = figure.add_subplot(rows, columns, panel + 1)
        if scenario == "passage":
            _draw_passage_wall(axes, geom, arena_half_size_m)
        for i, colour in enumerate(colours):
            axes.plot(demo[:, i, 0], demo[:, i, 1], "-", color=colour, lw=1.4, zorder=2)
            axes.plot(pred[:, i, 0], pred[:, i, 1], "--", color=colour, lw=1.4, zorder=3)
            axes.plot(*demo[0, i, :2], "o", mfc="none", mec=colour, ms=7, zorder=4)
            axes.plot(*demo[-1, i, :2], "s", color=colour, ms=6, zorder=4)
            axes.plot(*pred[-1, i, :2], "o", color=colour, mec="black", ms=6, zorder=5)
            axes.plot(*goal[i], "x", color=colour, ms=8, mew=2, zorder=5)
        axes.set_xlim(-arena_half_size_m, arena_half_size_m)
        axes.set_ylim(-arena_half_size_m, arena_half_size_m)
        axes.set_aspect("equal")
        axes.grid(alpha=0.3)
        axes.set_xlabel("x (m)")
        axes.set_ylabel("y (m)")
        axes.set_title(f"{scenario}, episode {panel}" if n_panels > 1 else scenario, fontsize=10)
    legend = [
        Line2D([], [], color="0.2", ls="-", label="expert"),
        Line2D([], [], color="0.2", ls="--", label="policy"),
        Line2D([], [], color="0.2", ls="", marker="o", mfc="none", label="start"),
        Line2D([], [], color="0.2", ls="", marker="x", mew=2, label="goal"),
        Line2D([], [], color="0.2", ls="", marker="s", label="expert end"),
        Line2D([], [], color="0.2", ls="", marker="o", mec="black", label="policy end"),
    ]
    figure.legend(
        handles=legend, loc="outside lower center", ncols=min(len(legend), 3), fontsize=8, frameon=False
    )
    if title:
        figure.suptitle(title)
    return _save(figure, path)


def _finite(value: Any) -> bool:
    return isinstance(value, int | float | np.number) and math.isfinite(float(value))


def plot_evaluation(result: EvaluationResult, path: Path | str, episode: int = 0) -> Path:
    """:func:`plot_trajectories` of one episode of an evaluation: its expert and policy paths."""
    return plot_trajectories(
        result.expert[episode, ..., :2],
        result.predicted[episode, ..., :2],
        result.goals[episode],
        result.geometry[episode],
        result.scenario,
        path,
    )


def plot_training_curves(
    runs: Mapping[str, Sequence[Mapping[str, Any]]],
    path: Path | str,
    metrics: Sequence[str] = ("val_L", "val_F"),
    horizon_key: str = "horizon",
    title: str | None = None,
) -> Path:
    """Metrics over training steps, one panel per metric and one line per run (the paper's Fig. 3).

    With runs trained at several noise levels and validated at one deployment noise it is also the
    paper's Fig. 4 as drawn there. A step plot of the training horizon ``K_e`` is added when the
    records carry it. Metric panels use a log scale when all their values are positive.

    Args:
        runs: ``{run label: records}``, e.g. ``{"curriculum": [...], "fixed K=5": [...]}``; a record
            is ``{"step": training step, metric: value, ...}``, as in the training log, and a record
            without one of the metrics is left out of that metric's panel.
        path: The PNG file to write.
        metrics: The metrics to draw, keys of the records.
        horizon_key: The records' key of the training horizon ``K_e``.
        title: Figure title.

    Returns:
        ``path``.
    """
    if not runs or not any(runs.values()):
        raise ValueError("no training records to plot: pass {run label: [records with 'step' and metrics]}")
    if not metrics:
        raise ValueError("no metrics to plot: pass at least one metric name, e.g. metrics=('val_L', 'val_F')")
    records = [record for run in runs.values() for record in run]
    for label, run in runs.items():
        for row, record in enumerate(run):
            if "step" not in record:
                raise ValueError(
                    f"training record {row} of run {label!r} has no 'step': every record needs one"
                )
    panels = list(metrics) + ([horizon_key] if any(horizon_key in record for record in records) else [])
    for metric in panels:
        if not any(_finite(record.get(metric)) for record in records):
            raise ValueError(
                f"no training record has a finite value of {metric!r}; keys found: "
                f"{sorted({key for record in records for key in record} - {'step'})}"
            )

    figure = Figure(figsize=(4.5 * len(panels), 3.6), layout="constrained")
    for panel, metric in enumerate(panels):
        axes = figure.add_subplot(1, len(panels), panel + 1)
        values_all = []
        for label, run in runs.items():
            points = sorted(
                (float(record["step"]), float(record[metric]))
                for record in run
                if _finite(record.get(metric))
            )
            if points:
                steps, values = zip(*points, strict=True)
                style = "steps-post" if metric == horizon_key else "default"
                axes.plot(steps, values, label=str(label), lw=1.5, drawstyle=style)
                values_all.extend(values)
        if metric != horizon_key and min(values_all) > 0:
            axes.set_yscale("log")
        axes.set_xlabel("training step")
        axes.set_ylabel("horizon K_e (steps)" if metric == horizon_key else metric)
        axes.grid(alpha=0.3, which="both")
    handles, labels = [], []
    for axes in figure.axes:
        for handle, label in zip(*axes.get_legend_handles_labels(), strict=True):
            if label not in labels:
                handles.append(handle)
                labels.append(label)
    figure.legend(handles, labels, loc="outside right upper", fontsize=8)
    if title:
        figure.suptitle(title)
    return _save(figure, path)


def plot_sigma_comparison(
    results: Mapping[float, Mapping[str, float]],
    path: Path | str,
    eval_sigma: float = 0.25,
    metrics: Sequence[str] = ("L", "E_pos", "F", "n_comp"),
    title: str | None = None,
) -> Path:
    """Models trained at several noise levels, all evaluated at one (the comparison of the paper's
    Fig. 4): one bar panel per metric, one bar per training sigma.

    Args:
        results: ``{training sigma: metrics at eval_sigma}``, e.g. ``{0.0: result.metrics, ...}``.
        path: The PNG file to write.
        eval_sigma: The noise every model was evaluated at, metres (labels only).
        metrics: The metrics to draw, keys of each metrics dict.
        title: Figure title; by default it names ``eval_sigma``.

    Returns:
        ``path``.
    """
    if not results:
        raise ValueError("no results to plot: pass {training sigma: metrics dict}")
    if not metrics:
        raise ValueError("no metrics to plot: pass at least one metric name, e.g. metrics=('L', 'F')")
    sigmas = sorted(results)
    for sigma in sigmas:
        missing = [metric for metric in metrics if not _finite(results[sigma].get(metric))]
        if missing:
            raise ValueError(
                f"the model trained at sigma={sigma:g} has no finite {missing}; pass all of {list(metrics)}"
            )

    colours = [colormaps["tab10"](i % 10) for i in range(len(sigmas))]
    names = [f"{sigma:g}" for sigma in sigmas]
    figure = Figure(figsize=(3.2 * len(metrics), 3.4), layout="constrained")
    for panel, metric in enumerate(metrics):
        axes = figure.add_subplot(1, len(metrics), panel + 1)
        values = [float(results[sigma][metric]) for sigma in sigmas]
        bars = axes.bar(names, values, color=colours)
        axes.bar_label(bars, fmt="%.3g", fontsize=8)
        axes.set_xlabel("training σ (m)")
        axes.set_ylabel(metric)
        axes.margins(y=0.15)
        axes.grid(alpha=0.3, axis="y")
    figure.suptitle(title or f"models evaluated at σ = {eval_sigma:g} m")
    return _save(figure, path)
