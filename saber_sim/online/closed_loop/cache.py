"""The drives no detector changes, kept on disk: recorded once, scored by every detector of any later run.

A cache folder holds ``meta.json`` (the format and every setting the drives depend on: the
preset, seed, episode counts, hours, background vehicles, the egos' configs, saber-sim's
version and a fingerprint of the simulation's source), ``drives.json`` (each drive's record)
and one parquet file of recorded rows per task (column ``drive``: the drive's index in its
group). A cache made with other settings or other simulation code is refused, naming what
differs, never used silently; a folder that is not a cache is refused too. A cache is written
whole or not at all (:mod:`saber_sim.util.atomic`).
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import asdict, replace
from pathlib import Path

import pandas as pd
from tqdm.auto import tqdm

import envs
import policies
import saber_sim
import saber_sim.data
from saber_sim import __version__
from saber_sim.online import safety
from saber_sim.online.closed_loop.drive import Drive, Setup, scored
from saber_sim.util.backends import Backend, run_tasks
from saber_sim.util.errors import UserError, listed
from saber_sim.util.jsonable import plain

FORMAT = "saber-sim-drive-cache-v1"
META, DRIVES = "meta.json", "drives.json"
#: the folders whose source the recorded drives depend on (the simulation, the egos, the recorder)
SOURCE_FOLDERS = tuple(Path(p).parent for p in (envs.__file__, policies.__file__, saber_sim.data.__file__))
#: and the closed loop's own modules that drive, warn, measure safety and store (not those that only report)
SOURCE_FILES = tuple(
    Path(safety.__file__).parent / name
    for name in ("safety.py", *(f"closed_loop/{m}.py" for m in ("drive", "episodes", "warnings", "cache")))
)


def source_files() -> list[Path]:
    """Every source file the recorded drives depend on: :data:`SOURCE_FOLDERS` and :data:`SOURCE_FILES`."""
    return [p for root in SOURCE_FOLDERS for p in sorted(root.rglob("*.py"))] + list(SOURCE_FILES)


def code_fingerprint() -> str:
    """sha256 of :func:`source_files`: any change to the simulation makes a new one, a change to a report none."""
    digest = hashlib.sha256()
    root = Path(saber_sim.__file__).parents[1]
    for path in source_files():
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def settings(**given) -> dict:
    """The cache's key: ``given`` (the run's settings, JSON-ready) with the format, version and code fingerprint."""
    return json.loads(json.dumps({"format": FORMAT, "saber_sim": __version__, "code": code_fingerprint(), **given}))


def check_cache(folder: Path, wanted: dict) -> bool:
    """Whether ``folder`` holds a cache of exactly ``wanted`` settings (False: absent or empty, to be written).

    A cache of other settings, or a folder that is not a cache, is a one-line UserError.
    """
    if not folder.exists() or (folder.is_dir() and not any(folder.iterdir())):
        return False
    try:
        found = json.loads((folder / META).read_text())
    except (OSError, ValueError):
        found = None
    if not isinstance(found, dict) or found.get("format") != FORMAT:
        raise UserError(f"{folder} is not a saber-sim drive cache; give --cache a folder of its own (or a new one)")
    differ = sorted(k for k in wanted.keys() | found.keys() if wanted.get(k) != found.get(k))
    if differ:
        raise UserError(
            f"{folder} caches drives of other settings or simulation code ({listed(differ, 5)} differ); give --cache "
            "another folder, or remove this one to record the drives anew"
        )
    return True


def write_records(folder: Path, wanted: dict, groups: Mapping[str, Sequence[Drive]]) -> None:
    """``meta.json`` and ``drives.json`` of the drive groups (their tables are written by the tasks)."""
    records = {
        name: [{k: v for k, v in asdict(d).items() if k not in ("table", "scores")} for d in drives]
        for name, drives in groups.items()
    }
    (folder / DRIVES).write_text(json.dumps(plain(records), allow_nan=False))  # an infinite min_ttc: null
    (folder / META).write_text(json.dumps(wanted, indent=2, allow_nan=False) + "\n")


def read_records(folder: Path) -> dict[str, list[Drive]]:
    """The drive groups of a cache, without their tables or scores."""
    try:
        records = json.loads((folder / DRIVES).read_text())
        return {
            name: [Drive(**{**r, "min_ttc": math.inf if r["min_ttc"] is None else r["min_ttc"]}) for r in rows]
            for name, rows in records.items()
        }
    except (OSError, ValueError, TypeError) as err:
        raise UserError(f"{folder} is a damaged drive cache ({type(err).__name__}); remove it and run again") from None


def table_files(folder: Path, group: str) -> list[Path]:
    """The parquet files of one group's recorded rows."""
    return sorted(folder.glob(f"{group}.*.parquet"))


def read_tables(path: Path) -> dict[int, pd.DataFrame]:
    """The recorded drives of one file, by their index in the group."""
    df = pd.read_parquet(path)
    return {int(i): g.drop(columns="drive").reset_index(drop=True) for i, g in df.groupby("drive", sort=True)}


def _scored_file(setup: Setup, drives: Sequence[Drive], first: int, path: Path) -> list[Drive]:
    """One task: ``drives`` (a cache's records from index ``first`` on) scored from the rows of the file ``path``."""
    if "torch" in sys.modules:
        import torch

        torch.set_num_threads(1)
    tables = read_tables(path)
    return [scored(setup, replace(d, table=tables.get(first + i))) for i, d in enumerate(drives)]


def score_cached(
    setup: Setup, drives: Sequence[Drive], files: Sequence[Path], workers: int = 1, progress: bool = False
) -> list[Drive]:
    """A cache's recorded drives scored by every detector of ``setup``, one task per file, in drive order.

    ``files`` are named ``<group>.<first index>.parquet``, in order.
    """
    firsts = [int(path.name.split(".")[-2]) for path in files]
    if firsts[:1] != [0] or firsts != sorted(firsts) or (firsts and firsts[-1] >= len(drives)):
        raise UserError(f"{files[0].parent} is a damaged drive cache (its files do not cover its drives); remove it")
    ends = [*firsts[1:], len(drives)]
    tasks = [(setup, drives[a:b], a, path) for a, b, path in zip(firsts, ends, files)]
    out: list[Drive] = []
    backend = Backend(workers=min(workers, max(1, len(tasks))))
    with tqdm(total=len(drives), desc="closed loop: scoring recorded drives", unit="ep", disable=not progress) as bar:
        for part in run_tasks(_scored_file, tasks, backend):
            out.extend(part)
            bar.update(len(part))
    return out
