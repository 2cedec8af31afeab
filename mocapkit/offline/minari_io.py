"""Minari datasets in and out, never over the network.

`collect` records episodes of a gymnasium-robotics environment into a real local Minari dataset
(`minari.create_dataset_from_buffers` with `EpisodeBuffer`s; no jax needed) under
``$MINARI_DATASETS_PATH``. `import_minari` turns a local Minari dataset into an ``offline``
mocapkit dataset: one clip per episode, one feature per array, values and dtypes exactly as
Minari's own ``iterate_episodes`` returns them.

Feature names: observation fields by their Dict keys (``observation``, ``achieved_goal``,
``desired_goal``; nested dicts joined with ``.``, e.g. ``achieved_goal.kettle``; a plain Box
observation is ``observation``), ``actions``, ``rewards``, ``terminations``, ``truncations``,
numeric infos as ``infos.<key>``. Observations (and infos recorded at reset) hold T + 1 entries
for T steps (``extra_frames=1``). Kitchen datasets also get ``tasks_completed`` (derived):
per observation, whether each task's achieved goal is within FrankaKitchen's 0.3 threshold of
its desired goal (the environment's own completion test).
"""

from __future__ import annotations

import contextlib
import itertools
import os
import re
import warnings
from dataclasses import dataclass
from importlib import metadata as package_metadata
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from mocapkit.clip import Clip, FeatureSpec
from mocapkit.errors import InputError, UsageError
from mocapkit.fileio import sha256_bytes, sha256_file
from mocapkit.offline.envs import env_dt, env_family, make_env, make_env_from_spec
from mocapkit.outputs import discard_staging, make_staging_dir, output_lock, writes
from mocapkit.shards.manifest import Manifest
from mocapkit.shards.writer import DEFAULT_SHARD_BYTES, DatasetWriter
from mocapkit.train.trainer import TrainedRun

D4RL_LICENSE = "CC BY 4.0 (D4RL datasets)"
D4RL_CITATION = ("J. Fu, A. Kumar, O. Nachum, G. Tucker, S. Levine. D4RL: Datasets for Deep "
                 "Data-Driven Reinforcement Learning. arXiv:2004.07219, 2020.")
MINARI_DATA_FILE = "main_data.hdf5"
POLICIES = ("random",)
IMPORTER_VERSION = 1
_DATASET_ID = re.compile(r"^([\w.-]+/)*[\w.-]+-v\d+$")

Progress = Callable[[int, int], None]


def minari_root() -> Path:
    """``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets`` (Minari's own rule), made
    absolute: Minari's storage doubles a relative path when it sizes a dataset it writes."""
    root = os.environ.get("MINARI_DATASETS_PATH")
    return (Path(root) if root else Path.home() / ".minari" / "datasets").absolute()


def check_dataset_id(dataset_id: str) -> None:
    """A Minari id ``(namespace/)name-vN`` by Minari's own rule (namespaces have at least two
    characters); UsageError otherwise."""
    from minari.dataset.minari_dataset import parse_dataset_id

    valid = bool(_DATASET_ID.match(dataset_id))
    if valid:
        try:
            parse_dataset_id(dataset_id)
        except (ValueError, TypeError):
            valid = False
    if not valid:
        raise UsageError(f"--dataset-id {dataset_id!r} must have the format namespace/name-vN "
                         "(e.g. local/antmaze-medium-v0; a namespace of at least two "
                         "characters, a version number)")


# -- collect ----------------------------------------------------------------------------------
def collect(env_id: str, episodes: int, max_steps: int, dataset_id: str,
            policy: str | TrainedRun = "random", seed: int = 0,
            progress: Progress | None = None, prior: TrainedRun | None = None,
            temperature: float = 1.0) -> Path:
    """Run ``episodes`` episodes of at most ``max_steps`` steps (an episode also ends when the
    environment terminates or its time limit truncates it; a cut at ``max_steps`` is recorded as
    a truncation) and save them as the local Minari dataset ``dataset_id``.

    Episode ``i`` resets with seed ``seed + i``; the random policy samples the action space
    seeded with ``seed``, so a seed gives the same dataset. Infos recorded per observation:
    AntMaze ``success``, ``qpos`` (15), ``qvel`` (14), ``goal`` (2) (as D4RL's AntMaze
    datasets); Kitchen ``episode_task_completions`` (bool per task, tasks sorted by name).
    ``policy`` is ``random`` or a loaded ``train bc`` run (`rollout.TrainedActor`: a random
    latent per episode, or latents sampled from the loaded ``prior`` run). Returns the dataset
    folder.
    """
    check_dataset_id(dataset_id)
    if episodes < 1 or max_steps < 1:
        raise UsageError("--episodes and --max-steps must be at least 1")
    if isinstance(policy, str) and policy not in POLICIES:
        raise UsageError(f"--policy must be random or a train bc run, not {policy!r}")
    if prior is not None and isinstance(policy, str):
        raise UsageError("--prior needs --policy RUN (a train bc run)")
    folder = minari_root() / dataset_id
    with output_lock(folder):
        if folder.exists():
            raise UsageError(f"Minari dataset {dataset_id} already exists at {folder}; choose "
                             f"another id or delete it (minari delete {dataset_id})")
        _collect(env_id, episodes, max_steps, dataset_id, policy, seed, progress, prior,
                 temperature)
    return folder


def _collect(env_id: str, episodes: int, max_steps: int, dataset_id: str,
             policy: str | TrainedRun, seed: int, progress: Progress | None,
             prior: TrainedRun | None, temperature: float) -> None:
    import minari

    family = env_family(env_id)
    env = make_env(env_id)
    try:
        env.action_space.seed(seed)
        if isinstance(policy, str):
            act = lambda observation, episode, step: env.action_space.sample()  # noqa: E731
        else:
            from mocapkit.offline.rollout import TrainedActor

            actor = TrainedActor(policy, prior, seed, temperature, max_episodes=episodes)
            low, high = env.action_space.low, env.action_space.high
            act = lambda observation, episode, step: np.clip(  # noqa: E731
                actor(observation, episode, step), low, high).astype(env.action_space.dtype)
        record_info = _info_recorder(env, family)
        buffers = []
        for index in range(episodes):
            buffers.append(_collect_episode(env, index, seed + index, max_steps, act,
                                            record_info))
            if progress:
                progress(index + 1, episodes)
        with warnings.catch_warnings(), staged_minari_dataset(dataset_id):
            warnings.simplefilter("ignore")  # Minari nags about unset optional metadata
            minari.create_dataset_from_buffers(
                dataset_id, buffers, env=env, algorithm_name=(
                    "random policy" if isinstance(policy, str) else
                    f"mocapkit train bc policy {policy.run.name}"
                    + (f" with prior {prior.run.name}" if prior else "")),
                author="mocapkit d4rl collect", description=(
                    f"{episodes} episodes of at most {max_steps} steps of {env_id} with the "
                    f"policy {policy if isinstance(policy, str) else policy.run}, seed {seed} "
                    "(mocapkit d4rl collect)."),
                requirements=_requirements())
    finally:
        env.close()


@contextlib.contextmanager
def staged_minari_dataset(dataset_id: str) -> Iterator[None]:
    """Minari writes the dataset ``dataset_id`` inside the block into a hidden staging root
    (``$MINARI_DATASETS_PATH`` pointed there); it is moved under the real root only when the
    block completes, so an interrupted write leaves nothing under the id."""
    folder = minari_root() / dataset_id
    staging = make_staging_dir(folder)
    saved = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(staging)
    try:
        yield
        os.replace(staging / dataset_id, folder)
    finally:
        if saved is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = saved
        discard_staging(staging)


def _collect_episode(env, episode_id: int, seed: int, max_steps: int, policy, record_info):
    from minari.data_collector import EpisodeBuffer

    observation, info = env.reset(seed=seed)
    observations, infos = [observation], [record_info(observation, info)]
    actions, rewards, terminations, truncations = [], [], [], []
    for step in range(max_steps):
        action = policy(observation, episode_id, step)
        observation, reward, terminated, truncated, info = env.step(action)
        observations.append(observation)
        infos.append(record_info(observation, info))
        actions.append(action)
        rewards.append(reward)
        terminations.append(terminated)
        truncations.append(truncated)
        if terminated or truncated:
            break
    else:
        truncations[-1] = True  # cut by max_steps
    return EpisodeBuffer(
        id=episode_id, seed=seed, observations=_stack(observations), actions=_stack(actions),
        rewards=np.asarray(rewards, np.float64), terminations=np.asarray(terminations, bool),
        truncations=np.asarray(truncations, bool), infos=_stack(infos))


def _stack(items: list) -> Any:
    """A list of (nested dicts of) arrays -> (nested dicts of) stacked arrays."""
    if isinstance(items[0], dict):
        return {key: _stack([item[key] for item in items]) for key in items[0]}
    return np.stack([np.asarray(item) for item in items])


def _info_recorder(env, family: str) -> Callable[[dict, dict], dict]:
    """Fixed-shape info arrays for one observation (Minari needs the same keys every step)."""
    unwrapped = env.unwrapped
    if family == "antmaze":
        data = unwrapped.ant_env.data

        def record(observation, info):
            return {"success": np.bool_(info["success"]), "qpos": data.qpos.copy(),
                    "qvel": data.qvel.copy(), "goal": observation["desired_goal"].copy()}
    else:
        tasks = sorted(unwrapped.goal)

        def record(observation, info):
            done = info["episode_task_completions"]
            return {"episode_task_completions": np.array([task in done for task in tasks])}
    return record


def _requirements() -> list[str]:
    return [f"{name}=={package_metadata.version(name)}"
            for name in ("mujoco", "gymnasium", "gymnasium-robotics", "minari")]


# -- import -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class MinariSource:
    """A local Minari dataset: its id (from its metadata) and its ``data`` folder."""

    dataset_id: str
    data_path: Path


def resolve_source(source: str | Path) -> MinariSource:
    """A Minari dataset id under `minari_root` or a dataset folder (or its ``data`` folder).

    A dataset that is not present is an `InputError` naming the folder it should be in and
    the command that fetches it on a networked machine.
    """
    path = Path(source).expanduser()
    if path.exists():
        data_path = path / "data" if (path / "data").is_dir() else path
        if not (data_path / "metadata.json").is_file():
            raise InputError(path, "not a Minari dataset folder (no data/metadata.json)")
    else:
        folder = minari_root() / str(source)
        data_path = folder / "data"
        if not (data_path / "metadata.json").is_file():
            raise InputError(folder, (
                f"Minari dataset {source} is not present locally. On a machine with network "
                f"access run `minari download {source}`, then copy its folder "
                f"(~/.minari/datasets/{source}) to {folder} here, or set MINARI_DATASETS_PATH "
                "to the folder that holds it; mocapkit never downloads"))
    from minari.dataset.minari_storage import MinariStorage

    try:
        dataset_id = MinariStorage.read_raw_metadata(data_path)["dataset_id"]
    except (ValueError, KeyError, OSError) as err:
        raise InputError(data_path, f"unreadable Minari metadata: {err}") from None
    return MinariSource(str(dataset_id), data_path)


@writes("out")
def import_minari(source: str | Path, out: str | Path, shard_bytes: int = DEFAULT_SHARD_BYTES,
                  progress: Progress | None = None) -> Manifest:
    """Write the Minari dataset ``source`` (see `resolve_source`) as the ``offline`` dataset
    ``out`` (HDF5 shards, source dtypes kept) and return its manifest.

    The manifest config records the Minari dataset id, its metadata (env spec, sizes, spaces),
    the sha256 of ``main_data.hdf5`` (or of every data file for other Minari formats), dt and
    the feature mapping. Episode ``i`` becomes clip ``episode_i``.
    """
    import minari
    from minari.dataset.minari_storage import MinariStorage

    from mocapkit.shards.rewrite import check_new_output

    out = Path(out)
    check_new_output(out)
    resolved = resolve_source(source)
    try:
        dataset = minari.MinariDataset(resolved.data_path)
        raw_metadata = MinariStorage.read_raw_metadata(resolved.data_path)
    except (ValueError, OSError, AssertionError) as err:
        raise InputError(resolved.data_path, f"Minari cannot open this dataset: {err}") from None
    family = _family_of(dataset)
    dt, dt_from = _dataset_dt(dataset)
    data_sha256 = content_sha256(resolved.data_path)
    episode_ids = [int(i) for i in dataset.episode_indices]
    try:
        seeds = [meta.get("seed") for meta in dataset.storage.get_episode_metadata(episode_ids)]
    except (OSError, KeyError) as err:
        raise InputError(resolved.data_path, f"Minari cannot read the episodes: {err}") from None
    episodes = _read(resolved.data_path, dataset.iterate_episodes(episode_ids))
    first = next(episodes, None)
    if first is None:
        raise InputError(resolved.data_path, "the Minari dataset has no episodes")
    arrays = episode_arrays(first, family)
    features, skipped = _feature_specs(arrays, len(first), dataset, family)
    is_d4rl = resolved.dataset_id.startswith("D4RL/")
    config = {
        "importer": f"mocapkit.offline.minari_io v{IMPORTER_VERSION}",
        "source": str(source),
        "minari_dataset_id": resolved.dataset_id,
        "minari_metadata": _readable_metadata(raw_metadata),
        "content_file": MINARI_DATA_FILE if (resolved.data_path / MINARI_DATA_FILE).is_file()
        else "all data files",
        "content_sha256": data_sha256,
        "env_family": family,
        "dt": dt, "dt_from": dt_from,
        "skipped_infos": skipped,
    }
    if "tasks_completed" in arrays:
        config["kitchen_tasks"] = _kitchen_tasks(first.observations)
    with DatasetWriter(out, "offline", features, formats=("h5",), shard_bytes=shard_bytes,
                       config=config, provenance={"minari_dataset_id": resolved.dataset_id,
                                                  "content_sha256": data_sha256}) as writer:
        names = [spec.name for spec in features]
        for index, (episode, seed) in enumerate(zip(itertools.chain([first], episodes), seeds)):
            arrays = episode_arrays(episode, family)
            _check_episode(resolved.data_path, episode, arrays, features)
            writer.add(Clip(
                clip_id=f"episode_{episode.id}", dt=dt,
                arrays={name: arrays[name] for name in names},
                source={"path": f"{resolved.dataset_id}/data/{config['content_file']}",
                        "sha256": data_sha256, "format": "minari",
                        "minari_dataset_id": resolved.dataset_id, "episode_id": int(episode.id),
                        "seed": None if seed is None else int(seed)},
                report={"steps": len(episode), "return": float(np.sum(episode.rewards)),
                        "terminated": bool(np.any(episode.terminations)),
                        "truncated": bool(np.any(episode.truncations))},
                license=D4RL_LICENSE if is_d4rl else "",
                citation=D4RL_CITATION if is_d4rl else ""))
            if progress:
                progress(index + 1, len(episode_ids))
    return writer.close()


def episode_arrays(episode, family: str) -> dict[str, np.ndarray]:
    """One Minari `EpisodeData` as flat named arrays (the mocapkit feature names)."""
    observations = episode.observations
    if isinstance(observations, (dict, tuple)):
        fields: dict[str, np.ndarray] = {}
        _flatten(observations, "", fields)
        arrays = {name: fields[name] for name in sorted(fields, key=lambda n: n != "observation")}
    else:
        arrays = {"observation": observations}
    actions = episode.actions
    if isinstance(actions, (dict, tuple)):
        _flatten(actions, "actions.", arrays)
    else:
        arrays["actions"] = actions
    arrays["rewards"] = episode.rewards
    arrays["terminations"] = episode.terminations
    arrays["truncations"] = episode.truncations
    if episode.infos:
        _flatten(episode.infos, "infos.", arrays)
    if family == "kitchen" and isinstance(observations, dict) and \
            isinstance(observations.get("achieved_goal"), dict):
        arrays["tasks_completed"] = kitchen_tasks_completed(observations)
    return arrays


def kitchen_tasks_completed(observations: dict) -> np.ndarray:
    """(T + 1, n_tasks) bool: ``|achieved - desired| < BONUS_THRESH`` per task (sorted names),
    FrankaKitchen's completion test."""
    from gymnasium_robotics.envs.franka_kitchen.kitchen_env import BONUS_THRESH

    achieved, desired = observations["achieved_goal"], observations["desired_goal"]
    return np.stack([np.linalg.norm(achieved[task] - desired[task], axis=-1) < BONUS_THRESH
                     for task in _kitchen_tasks(observations)], axis=-1)


def _kitchen_tasks(observations: dict) -> list[str]:
    return sorted(observations["achieved_goal"])


def _flatten(tree, prefix: str, out: dict[str, np.ndarray]) -> None:
    items = tree.items() if isinstance(tree, dict) else enumerate(tree)
    for key, value in items:
        name = f"{prefix}{key}"
        if isinstance(value, (dict, tuple)):
            _flatten(value, name + ".", out)
        else:
            out[name] = value


def _read(data_path: Path, episodes: Iterator) -> Iterator:
    """Minari's episode iterator; read failures become an `InputError` naming the dataset."""
    try:
        yield from episodes
    except (OSError, KeyError, ValueError) as err:
        raise InputError(data_path, f"Minari cannot read an episode: {err}") from None


def _feature_specs(arrays: dict[str, np.ndarray], steps: int, dataset,
                   family: str) -> tuple[list[FeatureSpec], list[str]]:
    """Specs from the first episode's arrays: dtype and per-step shape as Minari returns them;
    ``extra_frames`` 1 for per-observation arrays. Infos that are not numeric arrays of T or
    T + 1 entries are skipped (their names returned)."""
    specs, skipped = [], []
    for name, values in arrays.items():
        values = np.asarray(values)
        numeric = values.dtype.kind in "biuf"
        extra = len(values) - steps if values.ndim else -1
        if name.startswith("infos.") and (not numeric or extra not in (0, 1)):
            skipped.append(name)
            continue
        specs.append(FeatureSpec(
            name=name, shape=tuple(values.shape[1:]), units=_units(name, family),
            description=_description(name, extra), dtype=values.dtype.name,
            extra_frames=extra, hist_range=_hist_range(name, values, dataset, family)))
    return specs, skipped


def _units(name: str, family: str) -> str:
    if name in ("terminations", "truncations", "tasks_completed") or name == "infos.success":
        return "bool"
    if name == "rewards":
        return "reward per step"
    if name.startswith("actions"):
        return "action space units"
    if family == "antmaze" and name in ("achieved_goal", "desired_goal", "infos.goal"):
        return "m (maze XY)"
    return "SI: m, rad, m/s, rad/s"


def _description(name: str, extra: int) -> str:
    per = "per observation (T + 1 entries)" if extra == 1 else "per step (T entries)"
    if name == "tasks_completed":
        return ("derived: whether each task (sorted names, manifest config kitchen_tasks) is "
                "within FrankaKitchen's 0.3 completion threshold of its goal, " + per)
    if name.startswith("infos."):
        return f"Minari infos['{name[6:]}'], {per}"
    if name in ("actions", "rewards", "terminations", "truncations") or \
            name.startswith("actions."):
        return f"Minari {name}, {per}"
    return f"Minari observations['{name}'] ('.' joins nested Dict keys), {per}"


def _hist_range(name: str, values: np.ndarray, dataset, family: str) -> tuple[float, float]:
    if values.dtype.kind == "b":
        return (0.0, 1.0)
    if family == "antmaze" and name in ("achieved_goal", "desired_goal", "infos.goal"):
        return (-25.0, 25.0)  # maze XY in m (the large 12 x 9 maze of 4 m cells spans +-24 m)
    space = dataset.action_space if name == "actions" else None
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is not None and np.all(np.isfinite(low)) and np.all(np.isfinite(high)):
        return (float(np.min(low)), float(np.max(high)))
    return (-10.0, 10.0)


def _check_episode(where: Path, episode, arrays: dict, features: list[FeatureSpec]) -> None:
    steps = len(episode)
    for spec in features:
        values = arrays.get(spec.name)
        if values is None:
            raise InputError(where, f"episode {episode.id} lacks {spec.name}")
        if values.dtype != np.dtype(spec.dtype) or \
                values.shape != (steps + spec.extra_frames, *spec.shape):
            raise InputError(where, f"episode {episode.id}: {spec.name} is {values.dtype} "
                                    f"{values.shape}, the first episode's is {spec.dtype} "
                                    f"(T{spec.extra_frames and ' + 1' or ''}, {spec.shape})")


def _family_of(dataset) -> str:
    spec = dataset.env_spec
    try:
        return env_family(spec.id) if spec is not None else "unknown"
    except UsageError:
        return "unknown"


def _dataset_dt(dataset) -> tuple[float, str]:
    """Seconds per step from the environment the env spec rebuilds; 1.0 (one step) when the
    dataset has no spec or the environment cannot be built here."""
    spec = dataset.env_spec
    if spec is None:
        return 1.0, "no env spec in the dataset: dt = 1 step"
    try:
        env = make_env_from_spec(spec)
    except Exception as err:  # any failure to rebuild the env only loses dt
        return 1.0, f"env {spec.id} could not be built ({type(err).__name__}): dt = 1 step"
    try:
        dt = env_dt(env)
    finally:
        env.close()
    if dt is None:
        return 1.0, f"env {spec.id} has no dt: dt = 1 step"
    return dt, f"env {spec.id} dt (frame skip x MuJoCo timestep)"


def content_sha256(data_path: Path) -> str:
    """sha256 of ``main_data.hdf5``; for other Minari formats, of the sorted (name, sha256)
    list of every data file but metadata.json."""
    main = data_path / MINARI_DATA_FILE
    if main.is_file():
        return sha256_file(main)
    files = sorted(p for p in data_path.rglob("*") if p.is_file() and p.name != "metadata.json")
    return sha256_bytes("\n".join(f"{p.relative_to(data_path)} {sha256_file(p)}"
                                  for p in files).encode())


def _readable_metadata(raw: dict) -> dict:
    """Minari's metadata.json with the env specs parsed from their JSON strings."""
    import json

    readable = dict(raw)
    for key in ("env_spec", "eval_env_spec"):
        if isinstance(readable.get(key), str):
            try:
                readable[key] = json.loads(readable[key])
            except ValueError:
                pass
    return readable
