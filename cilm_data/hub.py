"""Share cilm datasets on the Hugging Face Hub: the card, the exact folder that is uploaded, the push.

The upload folder is the dataset's files (minus lerobot's temporary ``images/``, as
``LeRobotDataset.push_to_hub`` skips it) plus ``README.md`` (the card, from
``hub_cards/dataset_card.md``) and ``assets/trajectories.png`` (sample trajectories). A dry run
writes that folder to a new local path; a push builds the same folder in a temporary directory and
uploads it with huggingface_hub, so the dataset itself is never written to.

Cards are rendered with ``DatasetCard.from_template`` and never ``validate()``-d: validation is a
Hub call, and rendering must work offline.

The Hub helpers here (:func:`check_repo_id`, :func:`check_hub_access`, :func:`stage_files`,
:func:`upload_folder`) are shared with ``cilm_policy.hub``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import fields
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from huggingface_hub import DatasetCard, DatasetCardData, HfApi, get_token, is_offline_mode
from huggingface_hub.errors import (
    HfHubHTTPError,
    HFValidationError,
    OfflineModeIsEnabled,
    RevisionNotFoundError,
)
from huggingface_hub.utils import DEFAULT_IGNORE_PATTERNS, filter_repo_objects, validate_repo_id

from cilm_data.lerobot_io import _read_episode_metadata, read_info
from cilm_data.physics import Physics
from cilm_data.schema import (
    ACTION,
    GEOMETRY_NAMES,
    OBS_ENV,
    OBS_GOAL,
    OBS_STATE,
    SPLITS,
    TASK,
    TASKS,
    lerobot_features,
)

LICENSE = "apache-2.0"
CARD_TAGS = ("LeRobot", "robotics", "cilm", "multi-robot", "imitation-learning")
CARD_NAME = "README.md"
TEMPLATE_DIR = Path(__file__).resolve().parent.parent / "hub_cards"
DATASET_TEMPLATE = "dataset_card.md"
TRAJECTORY_PICTURE = "assets/trajectories.png"
PICTURE_EPISODES = 4
DRY_RUN_HINT = "pass --dry-run OUT to write the folder that would be uploaded without any network"
# What LeRobotDataset.push_to_hub leaves out: lerobot's temporary PNG frames.
DATASET_IGNORE_PATTERNS = ("images/",)
CITATION_BIBTEX = """@inproceedings{roche2025curriculum,
  title     = {Curriculum Imitation Learning of Distributed Multi-Robot Policies},
  author    = {Roche, Jes{\\'u}s and Sebasti{\\'a}n, Eduardo and Montijano, Eduardo},
  booktitle = {Eighth Iberian Robotics Conference (ROBOT 2025)},
  year      = {2025}
}"""

FEATURE_MEANINGS = {
    OBS_STATE: "robot states `[px, py, vx, vy]`, metres and m/s",
    OBS_GOAL: "goal positions `[gx, gy]`, metres (constant within an episode)",
    OBS_ENV: "scenario geometry, metres (constant within an episode)",
    ACTION: "acceleration command `[ax, ay]`, m/s^2",
}
PHYSICS_MEANINGS = {
    "dt_s": "sampling and integration period T, s",
    "accel_limit_mps2": "per-axis limit on the acceleration command, m/s^2",
    "max_speed_mps": "speed limit, m/s",
    "drag": "fraction of the velocity removed every step",
    "robot_radius_m": "robot radius, m",
    "arena_half_size_m": "positions are clamped to [-h, h] on both axes, m",
}


class HubError(ConnectionError):
    """The Hub cannot be reached, or refused the push; the message says what to do."""


# --- Hub helpers shared by datasets and policies ------------------------------------------------


def check_repo_id(repo_id: str) -> str:
    """Return ``repo_id`` if it is a valid ``user/name`` Hub id, else raise a ``ValueError``."""
    try:
        validate_repo_id(repo_id)
    except HFValidationError as err:
        raise ValueError(f"invalid --repo-id {repo_id!r}: {err}") from None
    if repo_id.count("/") != 1:
        raise ValueError(
            f"--repo-id must be USER/NAME (your Hub user or organisation, then a name), got {repo_id!r}"
        )
    return repo_id


def check_hub_access() -> HfApi:
    """A Hub client (``HF_ENDPOINT``, ``HF_TOKEN`` or the stored login), checked before anything is staged.

    Raises :class:`HubError` if offline mode is on, no token is set, or the Hub cannot be reached
    or rejects the token (one ``whoami`` call).
    """
    if is_offline_mode():
        raise HubError(
            "HF_HUB_OFFLINE=1 is set, so nothing can be pushed: unset it (and check the network) to push, or "
            + DRY_RUN_HINT
        )
    if get_token() is None:
        raise HubError(
            "not logged in to the Hugging Face Hub: run `hf auth login` (or `huggingface-cli login`) with a "
            "token that has write access, or set HF_TOKEN; or " + DRY_RUN_HINT
        )
    api = HfApi()
    with _hub_errors(api, "check your login"):
        api.whoami()
    return api


@contextlib.contextmanager
def _hub_errors(api: HfApi, action: str) -> Iterator[None]:
    """Turn huggingface_hub's and httpx's failures into one :class:`HubError` that says what to do."""
    try:
        yield
    except OfflineModeIsEnabled:
        raise HubError(
            f"cannot {action}: HF_HUB_OFFLINE=1 is set; unset it to push, or {DRY_RUN_HINT}"
        ) from None
    except HfHubHTTPError as err:
        status = err.response.status_code if err.response is not None else None
        if status in (401, 403):
            raise HubError(
                f"the Hub refused to {action} (HTTP {status}): log in with `hf auth login` (or "
                "`huggingface-cli login`) using a token with write access to that user or organisation"
            ) from None
        detail = err.server_message or str(err).splitlines()[0]
        raise HubError(f"the Hub failed to {action} (HTTP {status}): {detail}") from None
    except (httpx.HTTPError, OSError) as err:
        raise HubError(
            f"could not reach the Hub at {api.endpoint} to {action} ({err}): check the network (and "
            f"HF_ENDPOINT) and try again, or {DRY_RUN_HINT}"
        ) from None


def _link_or_copy(source: Path, target: Path) -> None:
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


def stage_files(
    source: Path,
    target: Path,
    ignore_patterns: Iterable[str] = (),
    allow_patterns: Iterable[str] | None = None,
    link: bool = False,
) -> list[str]:
    """Put into ``target`` the files of ``source`` that ``HfApi.upload_folder`` would upload.

    Args:
        source: The folder to share.
        target: An existing empty folder.
        ignore_patterns: Patterns (``upload_folder``'s syntax) to leave out, on top of
            huggingface_hub's defaults (``.git``, ``.cache/huggingface``).
        allow_patterns: If given, only files matching one of these are taken.
        link: Hard-link instead of copying where the file system allows (a temporary staging
            folder); copies keep a dry run independent of the source.

    Returns:
        The staged paths relative to ``target``, POSIX style, sorted.
    """
    source = Path(source)
    files = sorted(path.relative_to(source).as_posix() for path in source.glob("**/*") if path.is_file())
    kept = list(
        filter_repo_objects(
            files,
            allow_patterns=list(allow_patterns) if allow_patterns is not None else None,
            ignore_patterns=[*ignore_patterns, *DEFAULT_IGNORE_PATTERNS],
        )
    )
    for relative in kept:
        destination = target / relative
        destination.parent.mkdir(parents=True, exist_ok=True)
        if link:
            _link_or_copy(source / relative, destination)
        else:
            shutil.copy2(source / relative, destination)
    return kept


def upload_folder(
    folder: Path, repo_id: str, repo_type: str, private: bool | None, api: HfApi, tag: str | None = None
) -> str:
    """Create ``repo_id`` if needed and make its main branch exactly ``folder``, in one commit.

    Remote files that are not in ``folder`` are deleted in the same commit (a dataset keeping stale
    parquet files from an earlier push would be a different dataset); the Hub history keeps them.

    Args:
        folder: The staged upload folder.
        repo_id: ``user/name``.
        repo_type: ``"dataset"`` or ``"model"``.
        private: Create the repository private (``None``: the Hub's default); an existing
            repository keeps its visibility.
        api: A client from :func:`check_hub_access`.
        tag: A git tag to (re)point at the new commit, e.g. ``"v3.0"`` that LeRobot loaders need.

    Returns:
        The repository URL.
    """
    with _hub_errors(api, f"push {repo_type} {repo_id}"):
        url = api.create_repo(repo_id, repo_type=repo_type, private=private, exist_ok=True)
        api.upload_folder(
            repo_id=repo_id,
            folder_path=folder,
            repo_type=repo_type,
            commit_message="Upload with cilm-push",
            delete_patterns="*",
        )
        if tag is not None:
            with contextlib.suppress(RevisionNotFoundError):
                api.delete_tag(repo_id, tag=tag, repo_type=repo_type)
            api.create_tag(repo_id, tag=tag, repo_type=repo_type)
    return str(url)


def check_separate(source: Path, out: Path, what: str) -> None:
    """Refuse an ``out`` that is ``source``, inside it, or holds it (``--overwrite`` would delete it)."""
    source, out = Path(source).resolve(), Path(out).expanduser().resolve()
    if out == source or source in out.parents or out in source.parents:
        raise ValueError(f"--dry-run folder {out} overlaps the {what} {source}: choose a folder outside it")


def format_number(value: float) -> str:
    """A short human-readable number: integers as such, others to 4 significant digits."""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, int) or (isinstance(value, float) and math.isfinite(value) and value == int(value)):
        return str(int(value))
    return f"{value:.4g}"


def flatten(values: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``; other values are kept as they are."""
    flat: dict[str, Any] = {}
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, f"{name}."))
        else:
            flat[name] = value
    return flat


def template_path(name: str) -> Path:
    path = TEMPLATE_DIR / name
    if not path.exists():
        raise FileNotFoundError(
            f"card template {path} is missing: run cilm-push from a cilm source checkout (hub_cards/ sits "
            "beside cilm_data/)"
        )
    return path


# --- Dataset card ---------------------------------------------------------------------------------


def check_dataset_root(root: Path) -> Path:
    """The absolute root of a finished cilm dataset, or a ``FileNotFoundError`` that says what is missing."""
    root = Path(root).expanduser().absolute()
    if not root.is_dir():
        raise FileNotFoundError(
            f"no dataset folder at {root}: pass a folder made by cilm-generate or cilm-video2dataset"
        )
    read_info(root)
    if not (root / "meta" / "info.json").exists():
        raise FileNotFoundError(
            f"{root} is not a finished LeRobot dataset (no meta/info.json); write it again"
        )
    return root


def _summarise(values: list[Any]) -> str | None:
    """One line about a per-episode field over all episodes, or ``None`` for non-scalar fields."""
    present = [v for v in values if v is not None]
    if not present:
        return None
    missing = f"; missing in {len(values) - len(present)}" if len(present) < len(values) else ""
    if all(isinstance(v, bool) for v in present):
        return f"true in {sum(present)} of {len(present)}{missing}"
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in present):
        array = np.asarray(present, dtype=np.float64)
        if np.all(array == np.round(array)) and len(np.unique(array)) == len(array):
            span = f"{format_number(array.min())} to {format_number(array.max())}"
            return f"{len(array)} distinct, {span}{missing}"
        return (
            f"mean {format_number(array.mean())}, min {format_number(array.min())}, "
            f"max {format_number(array.max())}{missing}"
        )
    if all(isinstance(v, str) for v in present):
        distinct = sorted(set(present))
        shown = ", ".join(f"`{v}`" for v in distinct[:8])
        more = f" and {len(distinct) - 8} more" if len(distinct) > 8 else ""
        return f"{shown}{more}{missing}"
    return None


def _episode_rows(metadata: dict[int, dict[str, Any]]) -> list[dict[str, str]]:
    flat = [flatten(m) for m in metadata.values()]
    names = sorted({name for m in flat for name in m})
    rows = []
    for name in names:
        summary = _summarise([m.get(name) for m in flat])
        if summary is not None:
            rows.append({"name": name, "summary": summary})
    return rows


def _source_rows(source: dict[str, Any]) -> list[dict[str, str]]:
    rows = []
    for name, value in flatten({k: v for k, v in source.items() if k != "kind"}).items():
        shown = format_number(value) if isinstance(value, int | float) else f"`{json.dumps(value)}`"
        rows.append({"name": name, "value": value if isinstance(value, str) else shown})
    return rows


def _geometry_rows(scenario: str, stats: dict[str, Any]) -> list[dict[str, str]]:
    names = GEOMETRY_NAMES[scenario]
    if not names:
        return []
    low = np.asarray(stats[OBS_ENV]["min"]).reshape(-1)
    high = np.asarray(stats[OBS_ENV]["max"]).reshape(-1)
    return [
        {"name": name, "min": format_number(float(lo)), "max": format_number(float(hi))}
        for name, lo, hi in zip(names, low, high, strict=True)
    ]


def _schema_rows(scenario: str, n_robots: int) -> list[dict[str, str]]:
    rows = [
        {
            "key": key,
            "dtype": spec["dtype"],
            "shape": str(tuple(spec["shape"])),
            "meaning": FEATURE_MEANINGS[key] + (f": `{', '.join(spec['names'])}`" if key == OBS_ENV else ""),
        }
        for key, spec in lerobot_features(scenario, n_robots).items()
    ]
    rows.append({"key": TASK, "dtype": "string", "shape": "(1,)", "meaning": f'"{TASKS[scenario]}"'})
    return rows


def _frames_range(lengths: np.ndarray, fps: int) -> str:
    low, high = int(lengths.min()), int(lengths.max())
    if low == high:
        return f"{low} frames ({low / fps:.4g} s)"
    return f"{low} to {high} frames ({low / fps:.4g} to {high / fps:.4g} s)"


def dataset_card(root: Path, repo_id: str, picture: str = TRAJECTORY_PICTURE) -> DatasetCard:
    """Render the dataset card of the cilm dataset at ``root``, offline.

    Args:
        root: A cilm dataset folder.
        repo_id: The Hub id it is shared under (``user/name``), used in the loading examples.
        picture: Path of the trajectory picture relative to the card.
    """
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    root = check_dataset_root(root)
    info = read_info(root)
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    lengths = np.asarray(meta.episodes["length"])
    card_data = DatasetCardData(
        license=LICENSE,
        tags=[*CARD_TAGS, info.scenario],
        task_categories=["robotics"],
        configs=[{"config_name": "default", "data_files": "data/*/*.parquet"}],
        pretty_name=f"cilm {info.scenario}, {info.n_robots} robots",
    )
    shown = min(PICTURE_EPISODES, meta.total_episodes)
    episodes = "Episode 0" if shown == 1 else f"Episodes 0 to {shown - 1}"
    context = {
        "repo_id": repo_id,
        "repo_name": repo_id.split("/")[-1],
        "scenario": info.scenario,
        "task": TASKS[info.scenario],
        "n_robots": info.n_robots,
        "arena_size_m": format_number(2 * info.physics.arena_half_size_m),
        "geometry_rows": _geometry_rows(info.scenario, meta.stats),
        "physics_rows": [
            {
                "name": f.name,
                "value": format_number(getattr(info.physics, f.name)),
                "meaning": PHYSICS_MEANINGS.get(f.name, ""),
            }
            for f in fields(Physics)
        ],
        "source_kind": info.source.get("kind", "not recorded"),
        "source_rows": _source_rows(info.source),
        "episode_rows": _episode_rows(_read_episode_metadata(root)),
        "split_rows": [{"name": name, "size": len(info.split.get(name, []))} for name in SPLITS],
        "total_episodes": meta.total_episodes,
        "total_frames": meta.total_frames,
        "fps": meta.fps,
        "episode_frames": _frames_range(lengths, meta.fps),
        "schema_rows": _schema_rows(info.scenario, info.n_robots),
        "info_json": json.dumps(meta.info.to_dict(), indent=2),
        "picture": picture,
        "picture_caption": f"{episodes}: paths (lines), starts (discs) and goals (crosses).",
        "citation_bibtex": CITATION_BIBTEX,
    }
    return DatasetCard.from_template(card_data, template_path=str(template_path(DATASET_TEMPLATE)), **context)


# --- Trajectory picture ---------------------------------------------------------------------------


def _draw_passage(ax: Any, geometry: np.ndarray, half_m: float) -> None:
    from matplotlib.patches import Rectangle

    g = dict(zip(GEOMETRY_NAMES["passage"], geometry.tolist(), strict=True))
    left = g["gap_centre_x_m"] - g["gap_width_m"] / 2
    right = g["gap_centre_x_m"] + g["gap_width_m"] / 2
    bottom = g["wall_y_m"] - g["wall_thickness_m"] / 2
    for x0, x1 in ((-half_m, left), (right, half_m)):
        ax.add_patch(Rectangle((x0, bottom), x1 - x0, g["wall_thickness_m"], color="0.35", zorder=1))


def render_trajectories(root: Path, repo_id: str, out_png: Path, n_episodes: int = PICTURE_EPISODES) -> Path:
    """Draw the first ``n_episodes`` episodes of the dataset at ``root`` top-down into ``out_png``."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle

    info = read_info(root)
    n_episodes = min(n_episodes, LeRobotDatasetMetadata(repo_id, root=root).total_episodes)
    dataset = LeRobotDataset(repo_id, root=root, episodes=list(range(n_episodes)))
    columns = [OBS_STATE, OBS_GOAL, "episode_index"]
    if GEOMETRY_NAMES[info.scenario]:
        columns.append(OBS_ENV)
    table = dataset.hf_dataset.with_format("numpy").select_columns(columns)[:]
    episode_of_frame = np.asarray(table["episode_index"]).reshape(-1)
    shown = sorted(set(episode_of_frame.tolist()))[:n_episodes]
    half = info.physics.arena_half_size_m
    radius = info.physics.robot_radius_m
    figure = Figure(figsize=(3.2 * len(shown), 3.4), layout="constrained")
    axes = figure.subplots(1, len(shown), squeeze=False)[0]
    colours = [f"C{i % 10}" for i in range(info.n_robots)]
    for ax, episode in zip(axes, shown, strict=True):
        frames = np.flatnonzero(episode_of_frame == episode)
        positions = np.asarray(table[OBS_STATE][frames])[..., :2]
        goals = np.asarray(table[OBS_GOAL][frames[0]])
        if OBS_ENV in table:
            _draw_passage(ax, np.asarray(table[OBS_ENV][frames[0]]), half)
        for robot, colour in enumerate(colours):
            ax.plot(positions[:, robot, 0], positions[:, robot, 1], color=colour, lw=1.2)
            ax.add_patch(Circle(positions[0, robot], radius, color=colour, alpha=0.6))
            ax.plot(*goals[robot], marker="x", color=colour, ms=6, mew=1.5)
        ax.set(xlim=(-half, half), ylim=(-half, half), aspect="equal", title=f"episode {episode}")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out_png, dpi=90)
    return out_png


# --- Dry run and push -----------------------------------------------------------------------------


def stage_dataset(root: Path, repo_id: str, target: Path, link: bool = False) -> list[str]:
    """Write into the empty folder ``target`` exactly what a push of ``root`` uploads.

    Returns:
        The staged paths relative to ``target``, sorted.
    """
    root = check_dataset_root(root)
    # Ours replace any card or picture the dataset carries; never written through a hard link.
    ours = (CARD_NAME, TRAJECTORY_PICTURE)
    files = stage_files(root, target, ignore_patterns=[*DATASET_IGNORE_PATTERNS, *ours], link=link)
    render_trajectories(root, repo_id, target / TRAJECTORY_PICTURE)
    dataset_card(root, repo_id).save(target / CARD_NAME)
    return sorted([*files, *ours])


def dry_run_dataset(root: Path, repo_id: str, out: Path, overwrite: bool = False) -> Path:
    """Write the folder that ``cilm-push dataset`` would upload to the new folder ``out``; no network.

    ``out`` loads with ``LeRobotDataset(repo_id, root=out)`` and its ``README.md`` with
    ``DatasetCard.load``.
    """
    from cilm_data.lerobot_io import atomic_output_dir

    root = check_dataset_root(root)
    check_repo_id(repo_id)
    check_separate(root, out, "dataset")
    with atomic_output_dir(out, overwrite) as tmp:
        tmp.mkdir(parents=True)
        stage_dataset(root, repo_id, tmp)
    return Path(out).expanduser().absolute()


def push_dataset(root: Path, repo_id: str, private: bool | None = None) -> str:
    """Upload the cilm dataset at ``root`` to the Hub as ``repo_id``, with its card and the ``v3.0`` tag.

    Nothing under ``root`` is written. Raises :class:`HubError` (offline, not logged in, network,
    refused) before or instead of a partial push.

    Returns:
        The dataset repository URL.
    """
    from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION

    root = check_dataset_root(root)
    check_repo_id(repo_id)
    api = check_hub_access()
    with tempfile.TemporaryDirectory(prefix="cilm-push-") as tmp:
        stage_dataset(root, repo_id, Path(tmp), link=True)
        return upload_folder(Path(tmp), repo_id, "dataset", private, api, tag=CODEBASE_VERSION)
