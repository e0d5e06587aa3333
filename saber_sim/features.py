"""The paper's per-vehicle inputs, from a dataset table, offline and online alike.

For vehicle i at step t (Section 3.1 of the paper):

- ``X_t = c_t - c_{t-1}``: displacement over one step [m];
- ``L_t = l_t - c_t``: front/left/right lane nodes relative to the vehicle [m], with a
  permissibility mask;
- ``R_t^(i,j) = c_t^j - c_t^i``: offsets to the other vehicles [m], masked beyond ``d``.

A table (``saber_sim.data.schema``) is first turned into dense per-frame tensors
(:class:`FrameTensors`, every episode's frames stacked), windows are start indices into
those frames, and :func:`gather` materialises a batch of windows. The online wrapper feeds
its rolling buffer, a small table of the same schema, through the same two functions.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from saber_sim.util.errors import UserError

WINDOW = 15  #: T', window length [steps]
NEIGHBOUR_RADIUS = 45.0  #: d, neighbour attention radius [m]
#: driving regimes of a vehicle step (:func:`regime`), by which an alarm rule may be calibrated
REGIMES = ("keeping", "lateral", "slow")
LATERAL_SPEED = 0.5  # [m/s] a step moving sideways faster than this is "lateral" (a lane change, or a drift)
SLOW_SPEED = 15.0  # [m/s] a step slower than this is "slow"


@dataclass
class FrameTensors:
    """Dense per-frame features; frame axis F covers every episode's steps in order.

    Vehicle slots N are the episode's vehicles in ascending ``vehicle_id`` order, padded.
    """

    X: np.ndarray  # (F, N, 2) float32 displacement over the last step [m]
    C: np.ndarray  # (F, N, 2) float64 position [m]
    L: np.ndarray  # (F, N, 3, 2) float32 front/left/right lane node minus position [m]
    L_mask: np.ndarray  # (F, N, 3) bool, lane node permissible
    present: np.ndarray  # (F, N) bool
    label: np.ndarray  # (F, N) int8, -1 where absent
    episode_id: np.ndarray  # (F,) int64
    t: np.ndarray  # (F,) int64
    vehicle_id: np.ndarray  # (F, N) int64, -1 where absent

    @property
    def n_slots(self) -> int:
        return self.X.shape[1]

    def __len__(self) -> int:
        return self.X.shape[0]


@dataclass
class WindowBatch:
    """A batch of B windows of T steps, ready for a model (see the module docstring)."""

    X: np.ndarray  # (B, T, N, 2) float32
    L: np.ndarray  # (B, T, N, 3, 2) float32
    L_mask: np.ndarray  # (B, T, N, 3) bool
    R: np.ndarray  # (B, T, N, N, 2) float32, R[b, t, i, j] = c^j - c^i
    R_mask: np.ndarray  # (B, T, N, N) bool: both in the window and within d; diagonal True
    C: np.ndarray  # (B, T, N, 2) float64 positions
    vehicle_mask: np.ndarray  # (B, N) bool: vehicle present in all T steps of the window


#: the lane-node columns of a dataset (docs/design.md): the front, left and right nodes and whether each exists
LANE_NODE_COLUMNS = ("front_x", "front_y", "front_ok", "left_x", "left_y", "left_ok", "right_x", "right_y", "right_ok")
FEATURE_COLUMNS = ("episode_id", "t", "vehicle_id", "x", "y", "vx", "vy", "label", *LANE_NODE_COLUMNS)


def frame_tensors(
    table: pd.DataFrame | Mapping[str, np.ndarray], dt: float, n_slots: int | None = None
) -> FrameTensors:
    """Dense per-frame tensors of a table, episodes in ascending ``episode_id``, steps in order.

    ``table`` is a DataFrame in the dataset schema, or a mapping of its columns to arrays
    (the online wrapper's rows of one step, without the cost of building a DataFrame).
    ``dt`` [s] is the recording step; ``X = (vx, vy) * dt`` since the table's velocity is the
    position difference over ``dt`` (on a track's first row, the simulator's velocity).
    ``n_slots`` pads the vehicle axis (defaults to the most vehicles of any episode).
    """
    if dt <= 0:
        raise UserError(f"dt must be positive, got {dt}")
    cols = {c: np.asarray(table[c]) for c in FEATURE_COLUMNS}
    order = np.lexsort((cols["vehicle_id"], cols["t"], cols["episode_id"]))
    cols = {c: v[order] for c, v in cols.items()}
    episodes = cols["episode_id"]
    steps = cols["t"]
    vids = cols["vehicle_id"]

    # Frame index of each row: one frame per (episode, t) between each episode's first and last t.
    ep_keys, ep_inverse = np.unique(episodes, return_inverse=True)
    t_min = np.full(len(ep_keys), np.iinfo(np.int64).max)
    t_max = np.full(len(ep_keys), np.iinfo(np.int64).min)
    np.minimum.at(t_min, ep_inverse, steps)
    np.maximum.at(t_max, ep_inverse, steps)
    ep_len = t_max - t_min + 1 if len(ep_keys) else np.zeros(0, np.int64)
    ep_offset = np.concatenate([[0], np.cumsum(ep_len)[:-1]]).astype(np.int64)
    frame = ep_offset[ep_inverse] + steps - t_min[ep_inverse]
    n_frames = int(ep_len.sum())

    slot = _slots(ep_inverse, vids, len(ep_keys))
    needed = int(slot.max()) + 1 if len(slot) else 1
    n = needed if n_slots is None else n_slots
    if needed > n:
        raise UserError(f"an episode has {needed} vehicles but n_slots={n}; raise n_slots")

    X = np.zeros((n_frames, n, 2), np.float32)
    C = np.zeros((n_frames, n, 2), np.float64)
    L = np.zeros((n_frames, n, 3, 2), np.float32)
    L_mask = np.zeros((n_frames, n, 3), bool)
    present = np.zeros((n_frames, n), bool)
    label = np.full((n_frames, n), -1, np.int8)
    vehicle_id = np.full((n_frames, n), -1, np.int64)

    def xy(a: str, b: str) -> np.ndarray:
        return np.column_stack([cols[a], cols[b]]).astype(np.float64)

    pos = xy("x", "y")
    X[frame, slot] = xy("vx", "vy") * dt
    C[frame, slot] = pos
    for k, side in enumerate(("front", "left", "right")):
        ok = cols[f"{side}_ok"].astype(bool)
        L[frame, slot, k] = np.where(ok[:, None], xy(f"{side}_x", f"{side}_y") - pos, 0.0)
        L_mask[frame, slot, k] = ok
    present[frame, slot] = True
    label[frame, slot] = cols["label"].astype(np.int8)
    vehicle_id[frame, slot] = vids

    frame_episode = np.repeat(ep_keys, ep_len)
    frame_t = (
        np.concatenate([np.arange(a, b + 1) for a, b in zip(t_min, t_max)]) if len(ep_keys) else np.zeros(0, np.int64)
    )
    return FrameTensors(X, C, L, L_mask, present, label, frame_episode, frame_t.astype(np.int64), vehicle_id)


def _slots(episode_index: np.ndarray, vehicle_ids: np.ndarray, episodes: int) -> np.ndarray:
    """Each row's slot: the rank of its vehicle id within its episode (of ``episodes``)."""
    if episodes == 1:  # a live step or one drive: the ids' own rank, without the slower unique of (episode, id) pairs
        return np.unique(vehicle_ids, return_inverse=True)[1].reshape(-1)
    pair = np.stack([episode_index, vehicle_ids], axis=1)
    uniq_pairs, pair_inverse = np.unique(pair, axis=0, return_inverse=True)
    first_of_episode = np.searchsorted(uniq_pairs[:, 0], uniq_pairs[:, 0], side="left")
    return (np.arange(len(uniq_pairs)) - first_of_episode)[pair_inverse.reshape(-1)]


def concat_frames(parts: Sequence[FrameTensors]) -> FrameTensors:
    """Frame tensors of consecutive tables (whole episodes, ascending ids) as those of their concatenation.

    Each part's vehicle slots are padded to the widest part's, as :func:`frame_tensors` pads
    every episode to the widest episode, so a split read file by file gives the tensors of the
    whole split without the whole table in memory.
    """
    if len(parts) == 1:
        return parts[0]
    n = max(p.n_slots for p in parts)
    pad = {"X": 0.0, "C": 0.0, "L": 0.0, "L_mask": False, "present": False, "label": -1, "vehicle_id": -1}

    def padded(p: FrameTensors, name: str) -> np.ndarray:
        a = getattr(p, name)
        widths = [(0, 0)] * a.ndim
        widths[1] = (0, n - a.shape[1])
        return np.pad(a, widths, constant_values=pad[name])

    slotted = {name: np.concatenate([padded(p, name) for p in parts]) for name in pad}
    return FrameTensors(
        **slotted,
        episode_id=np.concatenate([p.episode_id for p in parts]),
        t=np.concatenate([p.t for p in parts]),
    )


def window_starts(frames: FrameTensors, T: int = WINDOW, stride: int = 1) -> np.ndarray:
    """Frame indices where a window of ``T`` steps starts inside one episode, every ``stride``.

    A window is kept when at least one vehicle is present in all of its steps.
    """
    if T < 2 or stride < 1:
        raise UserError(f"need T >= 2 and stride >= 1, got T={T}, stride={stride}")
    F = len(frames)
    if F < T:
        return np.zeros(0, np.int64)
    starts = np.arange(0, F - T + 1)
    same_episode = frames.episode_id[starts] == frames.episode_id[starts + T - 1]
    starts = starts[same_episode]
    starts = starts[_full_presence(frames.present, starts, T).any(axis=1)]
    # stride is counted from each episode's first window
    eps = frames.episode_id[starts]
    first_pos = np.searchsorted(eps, eps, side="left") if len(eps) else eps
    first = starts[first_pos] if len(eps) else starts
    return starts[(starts - first) % stride == 0].astype(np.int64)


def _full_presence(present: np.ndarray, starts: np.ndarray, T: int) -> np.ndarray:
    """(W, N) whether each vehicle slot is present in all T steps of each window."""
    csum = np.concatenate([np.zeros((1, present.shape[1]), np.int64), np.cumsum(present, axis=0)])
    return (csum[starts + T] - csum[starts]) == T


def shared_window_runs(frames: FrameTensors, starts: np.ndarray, T: int, most: int) -> Iterator[np.ndarray]:
    """``starts`` cut into runs of consecutive starts whose windows hold the same vehicles, of at most ``most``.

    The windows of a run together span ``len(run) + T - 1`` frames, and a vehicle is present in every
    one of those frames exactly when every window of the run holds it: ``gather(frames, run[:1], len(run) +
    T - 1)`` holds each frame of the run as each of its windows holds it.
    """
    starts = np.asarray(starts, np.int64)
    if not len(starts):
        return
    held = _full_presence(frames.present, starts, T)
    cuts = np.flatnonzero((np.diff(starts) != 1) | (held[1:] != held[:-1]).any(axis=1)) + 1
    for run in np.split(starts, cuts):
        for i in range(0, len(run), most):
            yield run[i : i + most]


def gather(frames: FrameTensors, starts: np.ndarray, T: int = WINDOW, d: float = NEIGHBOUR_RADIUS) -> WindowBatch:
    """Materialise windows starting at ``starts`` (vectorised over windows and vehicles).

    A vehicle takes part in a window only if present in all its steps (MAAD's rule); absent
    slots have zero features and all masks False.
    """
    idx = np.asarray(starts, np.int64)[:, None] + np.arange(T)
    vmask = _full_presence(frames.present, np.asarray(starts, np.int64), T)  # (B, N)
    step_mask = vmask[:, None, :]  # (B, 1, N)
    X = np.where(step_mask[..., None], frames.X[idx], 0.0).astype(np.float32)
    C = np.where(step_mask[..., None], frames.C[idx], 0.0)
    L = np.where(step_mask[..., None, None], frames.L[idx], 0.0).astype(np.float32)
    L_mask = frames.L_mask[idx] & step_mask[..., None]
    R = C[:, :, None, :, :] - C[:, :, :, None, :]
    pair = vmask[:, None, :, None] & vmask[:, None, None, :]
    within = (R**2).sum(-1) <= d * d
    R_mask = pair & within
    R = np.where(R_mask[..., None], R, 0.0).astype(np.float32)
    return WindowBatch(X, L, L_mask, R, R_mask, C, vmask)


def scatter_window_scores(frames: FrameTensors, starts: np.ndarray, errors: np.ndarray) -> np.ndarray:
    """Mean over windows of per-step errors: (W, T, N) -> (F, N), NaN where no window scored.

    ``errors`` is NaN where a window gives no score (absent vehicle, or a step without a
    prediction such as a window's first step).
    """
    W, T, N = errors.shape
    idx = (np.asarray(starts, np.int64)[:, None] + np.arange(T)).reshape(-1)
    e = errors.reshape(W * T, N)
    valid = np.isfinite(e)
    total = np.zeros((len(frames), N))
    count = np.zeros((len(frames), N))
    np.add.at(total, idx, np.where(valid, e, 0.0))
    np.add.at(count, idx, valid)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def vehicle_score_table(frames: FrameTensors, scores: np.ndarray) -> pd.DataFrame:
    """Per-vehicle per-step scores (F, N) as a table ``episode_id, t, vehicle_id, score, label``."""
    f, n = np.nonzero(frames.present)
    return pd.DataFrame(
        {
            "episode_id": frames.episode_id[f],
            "t": frames.t[f],
            "vehicle_id": frames.vehicle_id[f, n],
            "score": scores[f, n],
            "label": frames.label[f, n],
        }
    )


def frame_scores(scores: np.ndarray) -> np.ndarray:
    """AS_t: max over vehicles of the per-vehicle scores, NaN where none is defined. (F, N) -> (F,)"""
    has = np.isfinite(scores).any(axis=1)
    out = np.full(scores.shape[0], np.nan)
    out[has] = np.nanmax(scores[has], axis=1)
    return out


def regime(velocity: np.ndarray) -> np.ndarray:
    """The driving regime, an index into :data:`REGIMES`, of velocities ``(..., 2)`` [m/s] (x along the road, y
    across, as on saber-sim's and MAAD's straight carriageways): slow first, then lateral, else lane keeping."""
    v = np.asarray(velocity, float)
    speed = np.linalg.norm(v, axis=-1)
    return np.where(speed < SLOW_SPEED, 2, np.where(np.abs(v[..., 1]) > LATERAL_SPEED, 1, 0)).astype(np.int8)
