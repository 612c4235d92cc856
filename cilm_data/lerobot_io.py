"""Write episodes as a LeRobot v3.0 dataset with lerobot's own ``LeRobotDataset``, and read them back.

Layout of a cilm dataset folder::

    meta/info.json, meta/stats.json, meta/tasks.parquet, meta/episodes/...   lerobot's own
    data/chunk-000/file-000.parquet                                           lerobot's own
    meta/cilm.json             dataset-level physics, scenario, split, source (lerobot ignores it)
    meta/cilm_episodes.parquet per-episode metadata keyed by episode_index (lerobot ignores it)

Writes go to a hidden temporary folder next to the output, renamed into place at the end, so an
interrupted write never leaves a partial dataset under the final name.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import types
import uuid
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
from tqdm import tqdm

from cilm_data.episode import Episode, EpisodeBatch
from cilm_data.physics import Physics
from cilm_data.schema import (
    ACTION,
    OBS_ENV,
    OBS_GOAL,
    OBS_STATE,
    SIDECAR_DATASET,
    SIDECAR_EPISODES,
    SIDECAR_FORMAT_VERSION,
    SPLITS,
    TASKS,
    check_scenario,
    geometry_dim,
    lerobot_features,
)


@dataclass
class DatasetInfo:
    """What ``meta/cilm.json`` holds: the dataset-level facts every user of the data needs.

    Args:
        scenario: Scenario name.
        n_robots: Team size.
        physics: The robot model the data was made or measured with.
        split: Episode indices of each of ``train``, ``val`` and ``test``.
        source: Dataset-level source description (``{"kind": "sim", "expert": ...}`` or
            ``{"kind": "video", ...}``), free-form beyond ``kind``.
    """

    scenario: str
    n_robots: int
    physics: Physics
    split: dict[str, list[int]]
    source: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format_version": SIDECAR_FORMAT_VERSION,
            "scenario": self.scenario,
            "n_robots": self.n_robots,
            "physics": self.physics.to_dict(),
            "split": self.split,
            "source": self.source,
        }

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> DatasetInfo:
        return cls(
            scenario=values["scenario"],
            n_robots=int(values["n_robots"]),
            physics=Physics.from_dict(values["physics"]),
            split={name: [int(i) for i in values["split"].get(name, [])] for name in SPLITS},
            source=values.get("source", {}),
        )


def split_episodes(
    n_episodes: int, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
) -> dict[str, list[int]]:
    """A deterministic split by episode index: the first episodes train, then val, then test.

    Episodes of a generated dataset are independent draws, so contiguous blocks are as good as a
    shuffle and stay stable when a dataset is regenerated with more episodes at the end.
    """
    if len(fractions) != 3 or any(f < 0 for f in fractions) or abs(sum(fractions) - 1) > 1e-6:
        raise ValueError(f"split fractions must be three non-negative numbers summing to 1, got {fractions}")
    n_val = round(fractions[1] * n_episodes)
    n_test = round(fractions[2] * n_episodes)
    n_train = n_episodes - n_val - n_test
    return {
        "train": list(range(n_train)),
        "val": list(range(n_train, n_train + n_val)),
        "test": list(range(n_train + n_val, n_episodes)),
    }


def check_output_dir(out: Path, overwrite: bool) -> Path:
    """Fail early, with the fix in the message, if ``out`` cannot be written as a new folder."""
    out = Path(out).expanduser().absolute()
    if out.exists() and not overwrite:
        raise FileExistsError(f"output folder {out} already exists; pass --overwrite to replace it")
    parent = out.parent
    while not parent.exists():
        parent = parent.parent
    probe = parent / f".cilm-write-probe-{uuid.uuid4().hex}"
    try:
        probe.mkdir()
        probe.rmdir()
    except OSError as err:
        raise PermissionError(f"cannot write under {parent} ({err.strerror}); choose another --out") from err
    return out


@contextlib.contextmanager
def atomic_output_dir(out: Path, overwrite: bool) -> Iterator[Path]:
    """Yield a temporary folder that replaces ``out`` only if the block finishes without error."""
    out = check_output_dir(out, overwrite)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{uuid.uuid4().hex[:8]}"
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if out.exists():
        trash = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
        out.rename(trash)
        tmp.rename(out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        tmp.rename(out)


def _numeric_features(features: Any) -> bool:
    import datasets

    simple = (datasets.Value, datasets.Array2D, datasets.Array3D, datasets.Array4D, datasets.Array5D)
    lists = (datasets.Sequence, getattr(datasets, "List", datasets.Sequence))
    for feature in features.values():
        inner = feature.feature if isinstance(feature, lists) else feature
        if not isinstance(inner, simple) or inner.dtype in ("string", "large_string", "binary"):
            return False
    return True


def _columnar_from_dict(from_dict: Any) -> Any:
    """``datasets.Dataset.from_dict`` for numeric columns, built column-wise with a random fingerprint.

    The stock call encodes every row of an ``(T, n, 4)`` array separately and hashes the whole
    table for a fingerprint that a one-shot write never uses; both cost ~2/3 of a state-only
    episode write. The table built here goes through the same ``cast_array_to_feature`` that
    ``from_dict`` applies to Arrow input, so the stored data and schema are the same.
    """
    import datasets
    from datasets.features.features import numpy_to_pyarrow_listarray
    from datasets.fingerprint import generate_random_fingerprint
    from datasets.table import InMemoryTable, cast_array_to_feature

    def fast_from_dict(mapping, features=None, info=None, split=None, **kwargs):
        if features is None or info is not None or kwargs or not _numeric_features(features):
            return from_dict(mapping, features=features, info=info, split=split, **kwargs)
        columns = {}
        for key, values in mapping.items():
            array = np.asarray(values)
            storage = pa.array(array) if array.ndim == 1 else numpy_to_pyarrow_listarray(array)
            columns[key] = cast_array_to_feature(storage, features[key])
        return datasets.Dataset(
            InMemoryTable.from_pydict(columns),
            info=datasets.DatasetInfo(features=features),
            split=split,
            fingerprint=generate_random_fingerprint(),
        )

    return fast_from_dict


class _WriterDatasetsModule(types.ModuleType):
    """The ``datasets`` module as lerobot's writer sees it, with a columnar ``Dataset.from_dict``."""

    def __init__(self, module: types.ModuleType):
        super().__init__(module.__name__)
        self._module = module
        self.Dataset = type(
            "Dataset",
            (module.Dataset,),
            {"from_dict": staticmethod(_columnar_from_dict(module.Dataset.from_dict))},
        )

    def __getattr__(self, name: str) -> Any:
        return getattr(self._module, name)


@contextlib.contextmanager
def _state_only_writes(dataset: Any) -> Iterator[None]:
    """Speed up lerobot's per-episode write of state-only data from ~65 ms to ~15 ms (n = 12, 200 frames).

    Guarded swaps, each applied only when the private name it replaces exists, all undone on exit
    (they are module globals: do not write two datasets at once from threads of one process);
    ``tests/test_generate.py`` checks that data, episode metadata and stats equal a plain write:

    - ``dataset_writer.embed_images`` (a no-op ``map`` over rows without images) becomes the identity;
    - ``dataset_writer.datasets`` gets a ``Dataset.from_dict`` that builds numeric tables column-wise
      (see :func:`_columnar_from_dict`);
    - ``dataset_metadata.write_info``/``write_stats``, which rewrite ``info.json`` and ``stats.json``
      after every episode, are deferred to one write of the final values when the block ends;
    - ``dataset.meta.get_task_index`` (a pandas lookup per frame) is memoised for known tasks; an
      index never changes once assigned.
    """
    from lerobot.datasets import dataset_metadata, dataset_writer

    restore: list[tuple[Any, str, Any]] = []

    def swap(owner: Any, name: str, value: Any) -> None:
        restore.append((owner, name, getattr(owner, name)))
        setattr(owner, name, value)

    if hasattr(dataset_writer, "embed_images"):
        swap(dataset_writer, "embed_images", lambda hf_dataset: hf_dataset)
    module = getattr(dataset_writer, "datasets", None)
    if isinstance(module, types.ModuleType) and hasattr(getattr(module, "Dataset", None), "from_dict"):
        swap(dataset_writer, "datasets", _WriterDatasetsModule(module))
    deferred = {name: getattr(dataset_metadata, name, None) for name in ("write_info", "write_stats")}
    if all(callable(write) for write in deferred.values()):
        for name in deferred:
            swap(dataset_metadata, name, lambda *args, **kwargs: None)
    meta = dataset.meta
    lookup = meta.get_task_index
    known: dict[str, int] = {}

    def cached_task_index(task: str) -> int | None:
        if task not in known:
            index = lookup(task)
            if index is None:
                return None
            known[task] = index
        return known[task]

    meta.get_task_index = cached_task_index
    try:
        yield
    finally:
        del meta.get_task_index
        for owner, name, value in reversed(restore):
            setattr(owner, name, value)
    if all(callable(write) for write in deferred.values()):
        deferred["write_info"](meta.info, meta.root)
        if meta.stats is not None:
            deferred["write_stats"](meta.stats, meta.root)


def _episode_buffer(episode: Episode, index: int, fps: int) -> dict[str, Any]:
    frames = episode.n_frames
    buffer: dict[str, Any] = {
        "size": frames,
        "task": [TASKS[episode.scenario]] * frames,
        "episode_index": index,
        "frame_index": np.arange(frames, dtype=np.int64),
        "timestamp": (np.arange(frames) / fps).astype(np.float32),
        "index": np.zeros(frames, dtype=np.int64),
        "task_index": np.zeros(frames, dtype=np.int64),
        OBS_STATE: episode.states,
        OBS_GOAL: np.broadcast_to(episode.goals, (frames, *episode.goals.shape)),
        ACTION: episode.actions,
    }
    if episode.geometry.size:
        buffer[OBS_ENV] = np.broadcast_to(episode.geometry, (frames, episode.geometry.size))
    return buffer


def write_dataset(
    episodes: Iterable[Episode],
    out: Path,
    info: DatasetInfo,
    repo_id: str = "local/cilm",
    overwrite: bool = False,
    fast: bool = True,
    progress: bool = True,
    total: int | None = None,
) -> Path:
    """Write ``episodes`` as a LeRobot dataset at ``out`` and return its absolute path.

    Args:
        episodes: The episodes, all of ``info.scenario`` with ``info.n_robots`` robots.
        out: The dataset root; must not exist unless ``overwrite``.
        info: Dataset-level facts, saved to ``meta/cilm.json``.
        repo_id: The id lerobot records; any ``user/name`` for local use.
        overwrite: Replace an existing ``out`` (only once the new dataset is complete).
        fast: Use the guarded state-only write path (see :func:`_state_only_writes`).
        progress: Show a tqdm bar.
        total: Number of episodes, for the progress bar when ``episodes`` is a generator.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    check_scenario(info.scenario)
    features = lerobot_features(info.scenario, info.n_robots)
    fps = info.physics.fps
    rows: list[dict[str, Any]] = []
    with atomic_output_dir(out, overwrite) as tmp:
        dataset = LeRobotDataset.create(repo_id, fps=fps, features=features, root=tmp, use_videos=False)
        guard = _state_only_writes(dataset) if fast else contextlib.nullcontext()
        with guard:
            for index, episode in enumerate(
                tqdm(episodes, total=total, desc="writing", disable=not progress)
            ):
                if episode.n_robots != info.n_robots or episode.scenario != info.scenario:
                    raise ValueError(
                        f"episode {index} is {episode.scenario} with {episode.n_robots} robots, but the "
                        f"dataset is {info.scenario} with {info.n_robots}"
                    )
                dataset.save_episode(episode_data=_episode_buffer(episode, index, fps))
                rows.append(
                    {"episode_index": index, "metadata": json.dumps(episode.metadata, sort_keys=True)}
                )
        dataset.finalize()
        if not rows:
            raise ValueError("no episodes to write")
        n_written = len(rows)
        for name, members in info.split.items():
            if members and (min(members) < 0 or max(members) >= n_written):
                raise ValueError(f"split {name!r} names episodes outside 0..{n_written - 1}")
        (tmp / SIDECAR_DATASET).write_text(json.dumps(info.to_dict(), indent=2))
        pd.DataFrame(rows).to_parquet(tmp / SIDECAR_EPISODES, index=False)
    return Path(out).expanduser().absolute()


@dataclass
class CilmDataset:
    """A cilm dataset read back into memory.

    Args:
        root: The dataset folder.
        info: Its ``meta/cilm.json``.
        episodes: All episodes, in episode-index order.
    """

    root: Path
    info: DatasetInfo
    episodes: list[Episode]

    def split_indices(self, split: str) -> list[int]:
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}: choose one of {', '.join(SPLITS)}")
        indices = self.info.split.get(split, [])
        if not indices:
            raise ValueError(
                f"dataset {self.root} has no episodes in split {split!r}; regenerate it with one"
            )
        return indices

    def batch(self, split: str | None = None) -> EpisodeBatch:
        """The episodes of ``split`` (all when ``None``) as one in-memory tensor batch."""
        indices = list(range(len(self.episodes))) if split is None else self.split_indices(split)
        return EpisodeBatch.from_episodes([self.episodes[i] for i in indices], indices)


def read_info(root: Path) -> DatasetInfo:
    """The dataset-level facts of the cilm dataset at ``root``."""
    path = Path(root) / SIDECAR_DATASET
    if not path.exists():
        raise FileNotFoundError(
            f"{root} is not a cilm dataset (no {SIDECAR_DATASET}); make one with cilm-generate or "
            "cilm-video2dataset"
        )
    return DatasetInfo.from_dict(json.loads(path.read_text()))


def read_dataset(root: Path, repo_id: str = "local/cilm") -> CilmDataset:
    """Load the cilm dataset at ``root`` through ``LeRobotDataset``, offline, into episodes."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root).expanduser().absolute()
    info = read_info(root)
    dataset = LeRobotDataset(repo_id, root=root)
    columns = [OBS_STATE, OBS_GOAL, ACTION, "episode_index"]
    has_geometry = geometry_dim(info.scenario) > 0
    if has_geometry:
        columns.append(OBS_ENV)
    table = dataset.hf_dataset.with_format("numpy").select_columns(columns)[:]
    episode_of_frame = np.asarray(table["episode_index"]).reshape(-1)
    boundaries = np.flatnonzero(np.diff(episode_of_frame)) + 1
    starts = np.concatenate([[0], boundaries])
    ends = np.concatenate([boundaries, [len(episode_of_frame)]])
    metadata = _read_episode_metadata(root)
    episodes = []
    for start, end in zip(starts, ends, strict=True):
        index = int(episode_of_frame[start])
        episodes.append(
            Episode(
                states=table[OBS_STATE][start:end],
                goals=table[OBS_GOAL][start],
                actions=table[ACTION][start:end],
                scenario=info.scenario,
                geometry=table[OBS_ENV][start] if has_geometry else np.zeros(0, np.float32),
                metadata=metadata.get(index, {}),
            )
        )
    return CilmDataset(root=root, info=info, episodes=episodes)


def _read_episode_metadata(root: Path) -> dict[int, dict[str, Any]]:
    path = root / SIDECAR_EPISODES
    if not path.exists():
        return {}
    frame = pd.read_parquet(path)
    return {int(i): json.loads(m) for i, m in zip(frame["episode_index"], frame["metadata"], strict=True)}
