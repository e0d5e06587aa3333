"""Generate a labelled dataset from a preset: seeded, parallel, atomic.

Episode ``i`` draws everything (its scene, its env seed, any re-draws) from the ``i``-th
child of ``numpy.random.SeedSequence(seed)``, so a dataset is byte-identical for the same
seed and preset whatever the number of worker processes.
"""

from __future__ import annotations

import functools
import hashlib
import json
import multiprocessing as mp
import os
from collections.abc import Callable
from dataclasses import asdict, dataclass
from importlib import metadata

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from envs.divided_highway import DividedHighwayEnv
from envs.layouts import NORMAL_LAYOUTS
from policies.behaviour import IGNORE_BEFORE, Behaviour, BehaviourError, call_hook, get_behaviour
from saber_sim.atomic import output_dir
from saber_sim.data.io import is_dataset
from saber_sim.data.presets import Preset
from saber_sim.data.recorder import Recorder
from saber_sim.data.schema import ABNORMAL, DATASET_FORMAT, IGNORE, NORMAL, SPLITS, check_values, value_limits
from saber_sim.errors import UserError

MAX_REDRAWS = 50
#: worker processes allowed per CPU: more only queue for the cores and cost memory
MAX_WORKERS_PER_CPU = 4


@dataclass(frozen=True)
class EpisodeTask:
    episode_id: int
    split: str
    behaviour: str  # "normal" or a behaviour name
    seed: np.random.SeedSequence


def episode_tasks(preset: Preset, seed: int) -> list[EpisodeTask]:
    """Every episode of the dataset in file order: train, val, then test (normal first, then by class)."""
    kinds = (
        [("train", "normal")] * preset.train_episodes
        + [("val", "normal")] * preset.val_episodes
        + [("test", "normal")] * preset.test_normal_episodes
        + [("test", b) for b in preset.behaviours for _ in range(preset.test_per_class)]
    )
    children = np.random.SeedSequence(seed).spawn(len(kinds))
    return [EpisodeTask(i, split, b, s) for i, ((split, b), s) in enumerate(zip(kinds, children))]


def scene_config(preset: Preset, behaviour: str, rng: np.random.Generator) -> dict:
    """The env config of one episode: its duration and scene, drawn from the episode's stream."""
    if behaviour == "normal":
        return {
            "duration": float(rng.uniform(*preset.episode_duration)),
            "scene": {
                "layout": NORMAL_LAYOUTS[int(rng.integers(len(NORMAL_LAYOUTS)))],
                "behaviour": None,
                "intensity": 0.0,
                "onset": 0.0,
                "behaviour_duration": None,
            },
        }
    cls = get_behaviour(behaviour)
    layout = cls.layouts[int(rng.integers(len(cls.layouts)))]
    intensity = float(rng.uniform(*preset.intensity))
    active = float(rng.uniform(*(preset.behaviour_duration or cls.duration_range))) * preset.duration_scale
    tail = 0.0 if cls.until_end else float(rng.uniform(*preset.tail))
    earliest, latest = preset.onset
    onset = float(rng.uniform(earliest, min(latest, max(earliest, cls.latest_onset or latest))))
    shortest, longest = preset.episode_duration
    active = min(active, longest - onset - tail)  # the episode must fit its length range
    tail = max(tail, shortest - onset - active)
    return {
        "duration": onset + active + tail,
        "scene": {
            "layout": layout,
            "behaviour": behaviour,
            "intensity": intensity,
            "onset": onset,
            "behaviour_duration": active,
        },
    }


def base_config(preset: Preset) -> dict:
    return {
        "simulation_frequency": preset.simulation_frequency,
        "policy_frequency": preset.policy_frequency,
        "road": asdict(preset.road),
        "drivers": preset.drivers.to_dict(),
        "background_vehicles": preset.background_vehicles,
        "background_range": preset.background_range,
        "ego": "driver",
    }


def make_env(preset: Preset) -> DividedHighwayEnv:
    """An env for the preset's episodes (each episode resets it with its own scene)."""
    return DividedHighwayEnv(config=base_config(preset))


def _episode_errors(run: Callable[..., pd.DataFrame]) -> Callable[..., pd.DataFrame]:
    """Make a behaviour's failure in an episode a UserError naming the episode (it pickles across workers)."""

    @functools.wraps(run)
    def wrapped(preset: Preset, task: EpisodeTask, *args, **kwargs) -> pd.DataFrame:
        try:
            return run(preset, task, *args, **kwargs)
        except BehaviourError as err:
            raise UserError(f"episode {task.episode_id} ({task.split}, {task.behaviour}): {err}") from None

    return wrapped


@_episode_errors
def run_episode(preset: Preset, task: EpisodeTask, env: DividedHighwayEnv | None = None) -> pd.DataFrame:
    """Simulate and record one episode, re-drawing (in its own stream) normal scenes that go wrong.

    A normal scene is re-drawn if anyone crashes or leaves the paved road; an anomaly scene
    if that happens before the ignore band around onset. An anomaly episode's recording
    ends one step after a crash. ``env`` (default: a new one) must be one of ``preset``
    (:func:`make_env`); every reset sets its whole config, so one env serves many episodes.
    """
    rng = np.random.default_rng(task.seed)
    drawn = scene_config(preset, task.behaviour, rng)
    env = make_env(preset) if env is None else env
    for _ in range(MAX_REDRAWS):
        env_seed = int(rng.integers(2**31 - 1))
        config = drawn if task.behaviour == "normal" else _when_ready(env, preset, drawn, env_seed)
        df = None if config is None else _simulate(env, preset, task, config, env_seed)
        if df is not None:
            return df
    raise UserError(
        f"episode {task.episode_id} ({task.behaviour}): no valid scene in {MAX_REDRAWS} draws (vehicles crashed or "
        "left the road before the onset, or the behaviour's ready() never held); check the preset's road, traffic "
        "and durations, or the behaviour"
    )


def _when_ready(env: DividedHighwayEnv, preset: Preset, config: dict, env_seed: int) -> dict | None:
    """``config`` with the onset moved to when the behaviour's situation holds (``Behaviour.ready``).

    The scene is first run without the behaviour (driving before onset is the same either
    way); the onset becomes the first step at or after the drawn one where ``ready`` holds,
    and the episode is extended by the delay within the preset's longest episode. None if
    the situation never comes, or leaves less than 1 s of anomaly.
    """
    scene = config["scene"]
    cls = get_behaviour(scene["behaviour"])
    if cls.ready.__func__ is Behaviour.ready.__func__:
        return config
    env.reset(
        seed=env_seed, options={"config": {**base_config(preset), **config, "scene": {**scene, "behaviour": None}}}
    )
    subject, partner = env.road.vehicles[0], env.road.vehicles[1]
    longest = preset.episode_duration[1]
    for t in range(int(round(longest * preset.policy_frequency))):
        now = t * preset.dt
        if now >= scene["onset"] and call_hook(cls, "ready", subject, partner):
            tail = config["duration"] - scene["onset"] - scene["behaviour_duration"]
            active = min(scene["behaviour_duration"], longest - now - tail)
            if active < 1.0:
                return None
            return {"duration": now + active + tail, "scene": {**scene, "onset": now, "behaviour_duration": active}}
        env.advance()
    return None


def _simulate(env: DividedHighwayEnv, preset: Preset, task: EpisodeTask, config: dict, env_seed: int):
    env.reset(seed=env_seed, options={"config": {**base_config(preset), **config}})
    road = env.road
    rec = Recorder(road, preset.road, preset.dt, task.episode_id, preset.block)
    n_steps = int(round(config["duration"] * preset.policy_frequency))
    normal_until = np.inf if task.behaviour == "normal" else config["scene"]["onset"] - IGNORE_BEFORE
    rec.record(0)
    for t in range(1, n_steps):
        env.advance()
        rec.record(t)
        vs = rec.vehicles()
        crashed = any(v.crashed for v in vs)
        off = not preset.road.on_paved(np.array([v.position for v in vs])).all()
        if (crashed or off) and t * preset.dt < normal_until:
            return None
        if crashed:
            env.advance()
            rec.record(t + 1)
            break
    return rec.table()


def generate_tables(preset: Preset, seed: int, workers: int = 1, progress: bool = True) -> dict[str, pd.DataFrame]:
    """All splits as tables (no files written)."""
    tasks = episode_tasks(preset.validate(), seed)
    bar = tqdm(total=len(tasks), desc=f"generate {preset.id}", unit="ep", disable=not progress)
    parts: dict[str, list[pd.DataFrame]] = {s: [] for s in SPLITS}
    if workers <= 1:
        results = (run_episode(preset, t) for t in tasks)
        pool = None
    else:
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        pool = ctx.Pool(workers)
        results = pool.imap(_run_star, [(preset, t) for t in tasks], chunksize=4)
    try:
        for task, df in zip(tasks, results):
            parts[task.split].append(df)
            bar.update()
    finally:
        bar.close()
        if pool is not None:
            pool.terminate()
    return {s: pd.concat(p, ignore_index=True) if p else _empty() for s, p in parts.items()}


def _run_star(args) -> pd.DataFrame:
    preset, task = args
    return run_episode(preset, task)


def _empty() -> pd.DataFrame:
    from saber_sim.data.schema import empty_table

    return empty_table()


def generate(
    preset: Preset,
    seed: int,
    out: str | os.PathLike,
    workers: int = 1,
    overwrite: bool = False,
    progress: bool = True,
    maad: bool = False,
) -> dict:
    """Write ``out/{train,val,test}.parquet`` and ``out/meta.json`` (and ``out/maad/`` with ``maad``); returns the meta.

    ``out`` follows the output-folder rule of :mod:`saber_sim.atomic`: an existing folder is
    refused unless ``overwrite``, and even then only a saber-sim dataset (a ``meta.json``) is
    replaced. Everything is written to a temporary folder beside ``out``, created before the
    first episode runs (so an unwritable ``out`` fails at once), and moved into place at the
    end: an interrupted run leaves no dataset, and the next run removes its leftovers.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise UserError(f"seed must be an integer >= 0, got {seed!r}")
    check_workers(workers)
    preset = preset.validate()
    with output_dir(out, overwrite, is_dataset, "dataset") as tmp:
        tables = generate_tables(preset, seed, workers, progress)
        road = preset.road
        for split, df in tables.items():
            check_values(df, value_limits(road.length, road.paved_half_width), f"generated {split} split")
        hashes = {}
        for split, df in tables.items():
            path = tmp / f"{split}.parquet"
            df.to_parquet(path, index=False, engine="pyarrow", compression="zstd")
            hashes[f"{split}.parquet"] = hashlib.sha256(path.read_bytes()).hexdigest()
        meta = dataset_meta(preset, seed, tables, hashes)
        if maad:
            from saber_sim.data.maad import write_maad

            write_maad(tables, tmp / "maad")
        (tmp / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return meta


def check_workers(workers: int) -> None:
    """Worker processes must be an integer from 1 to :data:`MAX_WORKERS_PER_CPU` per CPU."""
    limit = MAX_WORKERS_PER_CPU * (os.cpu_count() or 1)
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= limit:
        raise UserError(
            f"--workers must be an integer from 1 to {limit} ({MAX_WORKERS_PER_CPU} per CPU), got {workers!r}"
        )


def dataset_meta(preset: Preset, seed: int, tables: dict[str, pd.DataFrame], hashes: dict[str, str]) -> dict:
    """Full generation config, versions, counts and content hash; deliberately no timestamps."""
    counts = {}
    for split, df in tables.items():
        acting = df[df["behavior"] != "normal"]
        episodes = df.groupby("episode_id")["behavior"].agg(lambda b: next((x for x in b if x != "normal"), "normal"))
        frame_label = _frame_labels(df)
        counts[split] = {
            "episodes": int(df["episode_id"].nunique()),
            "rows": int(len(df)),
            "episodes_per_class": {k: int(v) for k, v in episodes.value_counts().sort_index().items()},
            "frames": {
                name: int((frame_label == code).sum())
                for name, code in (("normal", NORMAL), ("abnormal", ABNORMAL), ("ignore", IGNORE))
            },
            "acting_rows": int(len(acting)),
        }
    return {
        "format": DATASET_FORMAT,
        "preset": preset.id,
        "preset_name": preset.name,
        "preset_version": preset.version,
        "seed": seed,
        "config": preset.to_dict(),
        "dt": preset.dt,
        "counts": counts,
        "files": hashes,
        "content_hash": hashlib.sha256("".join(hashes[k] for k in sorted(hashes)).encode()).hexdigest(),
        "versions": {p: _version(p) for p in ("saber-sim", "highway-env", "gymnasium", "numpy", "pandas", "pyarrow")},
    }


def _frame_labels(df: pd.DataFrame) -> np.ndarray:
    """MAAD's frame label: max over agents, with ignore (2) above abnormal (1)."""
    return df.groupby(["episode_id", "t"])["label"].max().to_numpy()


def _version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "unknown"
