"""AnomalyScoreWrapper: gymnasium API, info keys, online = causal offline scores, traffic churn, vector envs."""

from __future__ import annotations

import functools
from dataclasses import asdict, replace

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs
from envs.road import RoadGeometry
from policies.behaviour import get_behaviour
from saber_sim.data.lanes import BLOCK
from saber_sim.data.recorder import Recorder, StableIds
from saber_sim.features import WINDOW, FrameTensors, gather, window_starts
from saber_sim.models import detector_class
from saber_sim.models.base import Detector
from saber_sim.models.cvm import CVM
from saber_sim.models.ensemble import Ensemble
from saber_sim.models.saber import SaberVAE
from saber_sim.online import INFO_KEYS, AnomalyScoreWrapper
from saber_sim.online.scorer import LiveScorer, RoadRecording
from saber_sim.scoring import score_table

TRAFFIC = {"background_vehicles": 6}
#: a short road: vehicles leave it at the end during the episode
SHORT_ROAD = RoadGeometry(length=400.0)
SHORT = {"background_vehicles": 6, "road": asdict(SHORT_ROAD), "background_range": 300.0}
DETECTORS = {"cvm": CVM, "saber-vae": SaberVAE}
PER_VEHICLE = ("X", "C", "L", "L_mask", "present", "label", "vehicle_id")  # FrameTensors fields with a vehicle axis

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def _wrapped(
    config: dict | None = None, detector=None, env_id: str = envs.ENV_ID, threshold: float = 1.0, **kw
) -> AnomalyScoreWrapper:
    return AnomalyScoreWrapper(gym.make(env_id, config=config or {}), detector or CVM(), threshold=threshold, **kw)


def _select_like(wrapper: AnomalyScoreWrapper):
    """The wrapper's vehicle selection, rebuilt independently (all vehicles, or those within its sensor range)."""

    def select(vehicles):
        if wrapper.live.sensor_range is None:
            return list(vehicles)
        ego = wrapper.unwrapped.vehicle.position
        return [v for v in vehicles if np.linalg.norm(v.position - ego) <= wrapper.live.sensor_range]

    return select


def _rollout(wrapper: AnomalyScoreWrapper, steps: int, seed: int = 0, blind: int | None = None):
    """Infos of a rollout and the same rollout recorded as a dataset table (a separate Recorder).

    ``blind``: a step at which the wrapper's sensor sees only the ego (the others leave and come back).
    """
    sensor_range = wrapper.live.sensor_range
    _, info = wrapper.reset(seed=seed)
    env = wrapper.unwrapped
    geometry = getattr(env, "geometry", None)
    rec = Recorder(env.road, geometry, wrapper.live.dt, 0, select=_select_like(wrapper), ids=StableIds())
    rec.record(0)
    infos = [info]
    for t in range(1, steps):
        wrapper.live.sensor_range = 1e-3 if t == blind else sensor_range
        *_, terminated, truncated, info = wrapper.step(1)
        rec.record(t)
        infos.append(info)
        if terminated or truncated:
            break
    return infos, rec.table()


# -- gymnasium API ------------------------------------------------------------------------
@pytest.mark.parametrize("env_id, config", [(envs.ENV_ID, {}), ("highway-v0", {"vehicles_count": 10})])  # 10 of 50
def test_check_env_passes_made_and_unwrapped(env_id, config):
    check_env(_wrapped(config, env_id=env_id))
    check_env(AnomalyScoreWrapper(gym.make(env_id, config=config).unwrapped, SaberVAE(), threshold=1.0))


def test_spaces_observations_and_rewards_pass_through():
    plain, wrapped = gym.make(envs.ENV_ID, config=TRAFFIC), _wrapped(TRAFFIC, prefix="saber/")
    assert wrapped.observation_space == plain.observation_space and wrapped.action_space == plain.action_space
    (o1, _), (o2, _) = plain.reset(seed=3), wrapped.reset(seed=3)
    np.testing.assert_array_equal(o1, o2)
    for _ in range(5):
        o1, r1, *_, i1 = plain.step(1)
        o2, r2, *_, info = wrapped.step(1)
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2 and {k: v for k, v in info.items() if not k.startswith("saber/")} == i1
    assert {f"saber/{k}" for k in INFO_KEYS} <= set(info) and not set(INFO_KEYS) & set(info)


def test_info_types_warmup_and_flag():
    env = _wrapped(TRAFFIC, threshold=0.0)
    _, info = env.reset(seed=0)
    for t in range(WINDOW + 2):
        assert info["anomaly_warmup"] == (t < WINDOW - 1)
        assert isinstance(info["anomaly_score"], float) and isinstance(info["vehicle_scores"], dict)
        if info["anomaly_warmup"]:
            assert info["anomaly_score"] == 0.0 and info["vehicle_scores"] == {} and not info["anomaly_flag"]
        else:
            assert info["anomaly_score"] == max(info["vehicle_scores"].values())
            assert info["anomaly_flag"] == (info["anomaly_score"] > 0.0)
        assert (info["anomaly_label"], info["anomaly_acting_vehicle"], info["anomaly_class"]) == (0, None, "normal")
        *_, info = env.step(1)


def test_never_overwrites_existing_keys():
    inner = _wrapped(TRAFFIC)
    with pytest.raises(KeyError, match="never overwrites"):
        AnomalyScoreWrapper(inner, CVM(), threshold=1.0).reset(seed=0)
    both = AnomalyScoreWrapper(_wrapped(TRAFFIC), CVM(), threshold=2.0, prefix="second/")
    _, info = both.reset(seed=0)
    assert {"anomaly_score", "second/anomaly_score"} <= set(info)


def test_threshold_and_detector_arguments():
    with pytest.raises(ValueError, match="threshold"):
        AnomalyScoreWrapper(gym.make(envs.ENV_ID), CVM())
    det = CVM()
    det.threshold_ = 0.5
    assert AnomalyScoreWrapper(gym.make(envs.ENV_ID), det).threshold == 0.5
    assert isinstance(AnomalyScoreWrapper(gym.make(envs.ENV_ID), CVM, threshold=1.0).detector, CVM)  # a factory
    with pytest.raises(ValueError, match="sensor_range"):
        _wrapped(sensor_range=0.0)
    with pytest.raises(gym.error.ResetNeeded):
        AnomalyScoreWrapper(gym.make(envs.ENV_ID).unwrapped, CVM(), threshold=1.0).step(1)


def test_reset_clears_state_and_runs_repeat():
    env = _wrapped(TRAFFIC, SaberVAE())
    first, _ = _rollout(env, WINDOW + 5, seed=4)
    assert not first[-1]["anomaly_warmup"]
    _, info = env.reset(seed=4)
    assert info["anomaly_warmup"] and all(tr.steps == 1 for tr in env.live.tracks.values())
    again, _ = _rollout(env, WINDOW + 5, seed=4)
    fresh, _ = _rollout(_wrapped(TRAFFIC, SaberVAE()), WINDOW + 5, seed=4)
    ours = lambda infos: [{k: info[k] for k in INFO_KEYS} for info in infos]  # noqa: E731  (reset's 'action' is random)
    assert ours(first) == ours(again) == ours(fresh)  # ids and scores are deterministic


# -- online = causal offline --------------------------------------------------------------
@pytest.mark.parametrize("name", list(DETECTORS))
@pytest.mark.parametrize(
    "env_id, config, sensor_range",
    [
        (envs.ENV_ID, TRAFFIC, None),
        (envs.ENV_ID, SHORT, 40.0),
        ("highway-v0", {"vehicles_count": 8, "duration": 25}, None),
    ],
    ids=["saber", "saber-leaving-sensor", "highway-v0"],
)
def test_online_scores_equal_causal_offline_scores(name, env_id, config, sensor_range):
    wrapper = _wrapped(config, DETECTORS[name](), env_id, sensor_range=sensor_range)
    infos, table = _rollout(wrapper, 60, blind=30 if sensor_range else None)
    frames, vehicles = score_table(wrapper.detector, table, wrapper.live.dt, causal=True)
    vehicles = vehicles[np.isfinite(vehicles["score"])]
    offline = {(int(t), int(v)): s for t, v, s in zip(vehicles["t"], vehicles["vehicle_id"], vehicles["score"])}
    online = {(t, v): s for t, info in enumerate(infos) for v, s in info["vehicle_scores"].items()}
    assert online.keys() == offline.keys() and len(online) > 20
    np.testing.assert_allclose([online[k] for k in offline], list(offline.values()), rtol=1e-5, atol=1e-5)
    frame_score = dict(zip(frames["t"], frames["score"]))
    for t, info in enumerate(infos):
        expected = frame_score.get(t, np.nan)
        assert info["anomaly_warmup"] == (not np.isfinite(expected))
        if np.isfinite(expected):
            assert info["anomaly_score"] == pytest.approx(expected, rel=1e-5, abs=1e-5)


def _churning_frames(episodes: int = 1) -> FrameTensors:
    """Synthetic frames of 40 steps per episode while vehicles join, leave and return."""
    rng = np.random.default_rng(0)
    F, N = 40 * episodes, 5
    C = np.cumsum(rng.normal([5.0, 0.0], [0.3, 0.2], (F, N, 2)), axis=0)
    C[..., 0] += np.arange(N) * 12.0
    present = np.ones((F, N), bool)
    present[:11, 3] = False  # joins late: complete at t = 25, when vehicle 1 leaves (same count, other set)
    present[25:, 1] = False  # leaves
    present[28:31, 4] = False  # leaves and returns
    X = np.concatenate([C[:1] * 0, np.diff(C, axis=0)]).astype(np.float32)
    L, L_mask = rng.normal(0, 4, (F, N, 3, 2)).astype(np.float32), rng.random((F, N, 3)) > 0.3
    return FrameTensors(
        X,
        C,
        L,
        L_mask,
        present,
        np.zeros((F, N), np.int8),
        np.arange(F) // 40,
        np.arange(F) % 40,
        np.tile(np.arange(N), (F, 1)),
    )


@pytest.mark.parametrize("name", ["saber-vae", "att-lstm-vae", "vv-rae", "rae-pred"])
def test_step_scorer_equals_window_errors_through_churn(name):
    """The incremental scorer against whole-window errors while vehicles join, leave and return."""
    det = detector_class(name)()
    frames = _churning_frames()
    present, F = frames.present, len(frames)
    scorer = det.step_scorer()
    for t in [*range(WINDOW - 1, 35), *range(36, F)]:  # a skipped step must not reuse the cache
        full = present[t - WINDOW + 1 : t + 1].all(axis=0)
        ids = np.flatnonzero(full)
        sub = replace(frames, **{f: getattr(frames, f)[:, ids] for f in PER_VEHICLE})
        batch = gather(sub, np.array([t - WINDOW + 1]))
        # tight: an untrained net is insensitive, a stale cache moves errors by only ~1e-5 m
        np.testing.assert_allclose(scorer(batch, ids, t), det.window_errors(batch)[0, -1], rtol=0, atol=3e-6)


@pytest.mark.parametrize("name", ["saber-vae", "att-lstm-vae", "vv-rae", "rae-pred", "saber-vae+cvm"])
@pytest.mark.parametrize("method", ["causal_vehicle_scores", "starts_errors"])
def test_scores_equal_window_by_window_through_churn(name, method):
    """Steps embedded once for all the windows that hold the same vehicles (an ensemble: each member's own
    scores, combined): the errors of each window alone (``Detector``'s methods, through ``window_errors``),
    over an episode boundary, with windows of at most 7 starts sharing a run."""
    frames = _churning_frames(episodes=2)
    members = [detector_class(m)() for m in name.split("+")]
    for member in members:
        member.eval_batch_size = 7
    det = Ensemble(members) if len(members) > 1 else members[0]
    if len(members) > 1:
        det.set_scales(frames)
    args = (frames,) if method == "causal_vehicle_scores" else (frames, window_starts(frames))
    shared = getattr(det, method)(*args)
    alone = getattr(Detector, method)(det, *args)
    np.testing.assert_array_equal(np.isnan(shared), np.isnan(alone))
    assert np.isfinite(alone).sum() > 100
    np.testing.assert_allclose(shared, alone, rtol=0, atol=1e-6)


# -- traffic churn ------------------------------------------------------------------------
def test_vehicles_appearing_and_leaving_keep_memory_bounded():
    env = _wrapped(SHORT, SaberVAE(), sensor_range=40.0)
    env.reset(seed=1)
    ids_of = {}  # vehicle object -> id: ids are stable
    seen, returned = set(env.live.tracks), set()
    blinded = False
    for _step in range(1, 100):
        blind = not blinded and len(env.live.tracks) > 1  # one blind step: only the ego stays in range
        blinded |= blind
        env.live.sensor_range = 1e-3 if blind else 40.0
        before = set(env.live.tracks)
        *_, terminated, truncated, info = env.step(1)
        sensed = [v for v in _select_like(env)(env.unwrapped.road.vehicles) if 0 <= v.position[0] <= SHORT_ROAD.length]
        for v, vid in zip(sensed, env.live.recorder.ids(sensed)):
            assert ids_of.setdefault(v, vid) == vid
        live = env.live
        assert set(live.tracks) == set(live.recorder.last) and len(live.tracks) == len(sensed)  # departed dropped
        assert set(info["vehicle_scores"]) <= {vid for vid, tr in env.live.tracks.items() if tr.steps >= WINDOW}
        back = (set(env.live.tracks) - before) & seen
        assert all(env.live.tracks[vid].steps == 1 for vid in back)  # a new track
        returned |= back
        seen |= set(env.live.tracks)
        sizes = env.buffer_sizes()
        assert sizes["buffered_steps"] <= WINDOW * sizes["tracks"] and sizes["last_positions"] == sizes["tracks"]
        if terminated or truncated:
            break
    assert returned and seen - set(env.live.tracks)  # some came back, others left for good


# -- vector envs, highway-v0, ground truth -------------------------------------------------
def _make_wrapped(detector) -> AnomalyScoreWrapper:
    return AnomalyScoreWrapper(gym.make(envs.ENV_ID, config=TRAFFIC), detector, threshold=1.0)


@pytest.mark.parametrize("vector", [gym.vector.SyncVectorEnv, gym.vector.AsyncVectorEnv])
def test_vector_envs(vector):
    factory = functools.partial(SaberVAE)  # built in each env (in each worker for AsyncVectorEnv)
    venv = vector([functools.partial(_make_wrapped, factory), functools.partial(_make_wrapped, CVM())])
    try:
        _, info = venv.reset(seed=[0, 1])
        assert info["anomaly_warmup"].tolist() == [True, True]
        for _ in range(WINDOW):
            _, _, _, _, info = venv.step(np.ones(2, np.int64))
        assert info["anomaly_score"].shape == (2,) and (info["anomaly_score"] > 0).all()
        assert not info["anomaly_warmup"].any() and info["vehicle_scores"]
    finally:
        venv.close()


def test_highway_v0_ids_and_on_road():
    env = _wrapped({"vehicles_count": 6}, SaberVAE(), "highway-v0")
    infos, table = _rollout(env, WINDOW + 1)
    vehicles = env.unwrapped.road.vehicles
    assert env.live.recorder.ids(vehicles) == list(range(len(vehicles)))  # order of first appearance
    assert set(infos[-1]["vehicle_scores"]) == set(range(len(vehicles)))
    assert table["on_road"].all() and set(table["lane_from"]) == {"0"}


@pytest.mark.parametrize("behaviour", ["wrong_way", "right_spreading"])
def test_ground_truth_matches_recorded_labels(behaviour):
    layout = get_behaviour(behaviour).layouts[0]
    scene = {"layout": layout, "behaviour": behaviour, "intensity": 0.8, "onset": 2.0, "behaviour_duration": 3.0}
    env = _wrapped({"scene": scene, "duration": 8.0, "ego": "agent"})
    infos, table = _rollout(env, 40)
    frame_label = table.groupby("t")["label"].max()
    labels = [info["anomaly_label"] for info in infos]
    assert labels == frame_label.tolist() and {0, 1, 2} <= set(labels)
    for info in infos:
        acting = info["anomaly_label"] > 0
        assert info["anomaly_acting_vehicle"] == (0 if acting else None)
        assert info["anomaly_class"] == (behaviour if acting else "normal")
    assert -1 not in table["vehicle_id"].tolist()  # the agent ego is recorded under a fresh id


def test_recorder_starts_a_new_track_after_a_gap():
    """A vehicle back in the selection after a gap gets the simulator's velocity, not the displacement over the gap."""
    env = gym.make(envs.ENV_ID, config=TRAFFIC).unwrapped
    env.reset(seed=0)
    hidden: set[int] = set()
    rec = Recorder(env.road, env.geometry, 0.2, 0, select=lambda vs: [v for v in vs if v.vid not in hidden])
    for t in range(3):
        hidden = {0} if t == 1 else set()
        rec.record(t)
        if t < 2:
            env.advance()
    table = rec.table()
    row = table[(table["t"] == 2) & (table["vehicle_id"] == 0)].iloc[0]
    v = env.road.vehicles[0]
    assert (row["vx"], row["vy"]) == pytest.approx(tuple(v.velocity))
    assert set(table.loc[table["t"] == 1, "vehicle_id"]) == set(range(1, len(env.road.vehicles)))


def test_score_ego_false_scores_the_others_and_keeps_the_ego_as_their_neighbour():
    import gymnasium as gym

    import envs
    from saber_sim.models.cvm import CVM
    from saber_sim.online import AnomalyScoreWrapper

    env = AnomalyScoreWrapper(
        gym.make(envs.ENV_ID, config={"ego": "agent", "background_vehicles": 2}).unwrapped,
        CVM(),
        threshold=1.0,
        score_ego=False,
    )
    env.reset(seed=0)
    ego = env.unwrapped.vehicle
    for _ in range(16):
        _, _, _, _, info = env.step(1)
    others = {v.vid for v in env.unwrapped.road.vehicles if v is not ego}
    assert info["vehicle_scores"] and set(info["vehicle_scores"]) <= others
    ego_id = env.live.recorder.ids([ego])[0]
    assert ego_id in env.live.tracks  # recorded: a neighbour in the others' features
    both = AnomalyScoreWrapper(
        gym.make(envs.ENV_ID, config={"ego": "agent", "background_vehicles": 2}).unwrapped, CVM(), threshold=1.0
    )
    both.reset(seed=0)
    for _ in range(16):
        *_, with_ego = both.step(1)
    assert {k: v for k, v in with_ego["vehicle_scores"].items() if k != ego_id} == info["vehicle_scores"]


def test_scorers_sharing_a_recording_see_what_each_sees_recording_its_own(monkeypatch):
    rows = [0]
    record = Recorder.rows

    def counted(self, t):
        rows[0] += 1
        return record(self, t)

    monkeypatch.setattr(Recorder, "rows", counted)
    env = gym.make(envs.ENV_ID, config={"ego": "agent", **TRAFFIC}).unwrapped

    def views(shared: bool) -> list:
        scorers = [LiveScorer(CVM(), score_ego=False), LiveScorer(CVM(), score_ego=True)]
        env.reset(seed=3)
        scorers[0].reset(env)
        scorers[1].reset(env, scorers[0].recording if shared else None)
        rows[0], out = 0, []
        for t in range(30):
            out.append([asdict(live.observe(t)) for live in scorers])
            env.step(1)
        return out, rows[0]

    (together, recorded), (alone, twice) = views(True), views(False)
    assert together == alone and any(view[1]["scores"] for view in together)
    assert (recorded, twice) == (30, 60)  # one recording of each step for both scorers
    with pytest.raises(ValueError, match="sensor range"):
        LiveScorer(CVM(), sensor_range=50.0).reset(env, RoadRecording(env, BLOCK))
    with pytest.raises(ValueError, match="block"):
        LiveScorer(CVM(), block=BLOCK + 1).reset(env, RoadRecording(env, BLOCK))


# -- alarms and the one-dict convention ---------------------------------------------------
def test_alarms_in_info_follow_the_rule_on_the_wrappers_own_scores():
    from saber_sim.online.alarms import AlarmRule, alarm_state, cusum, fingerprint

    det = CVM()
    rule = AlarmRule(0.05, 0.1, 1.0, {"fingerprint": fingerprint(det)})
    env = _wrapped(TRAFFIC, det, alarm=rule)
    _, info = env.reset(seed=1)
    infos = [info]
    for _ in range(40):
        infos.append(env.step(1)[4])
    vids = sorted({v for i in infos for v in i["vehicle_scores"]})
    scores = np.array([[i["vehicle_scores"].get(v, np.nan) for i in infos] for v in vids])
    on, raised = alarm_state(cusum(scores, rule.reference), rule.threshold)
    for t, i in enumerate(infos):
        assert i["anomaly_alarm_vehicles"] == [v for k, v in enumerate(vids) if on[k, t]]
        assert i["anomaly_alarm_raised"] == [v for k, v in enumerate(vids) if raised[k, t]]
        assert i["anomaly_alarm"] == bool(i["anomaly_alarm_vehicles"])
    assert any(i["anomaly_alarm"] for i in infos)  # the low rule does fire on this traffic
    with pytest.raises(ValueError, match="calibrate one for this detector"):
        _wrapped(TRAFFIC, CVM(window=10), alarm=rule)


def test_without_a_rule_there_is_never_an_alarm():
    env = _wrapped(TRAFFIC, threshold=0.0)
    _, info = env.reset(seed=0)
    for _ in range(WINDOW + 3):
        assert (info["anomaly_alarm"], info["anomaly_alarm_vehicles"], info["anomaly_alarm_raised"]) == (False, [], [])
        info = env.step(1)[4]


def test_info_key_puts_everything_in_one_dict():
    flat = _wrapped(TRAFFIC)
    nested = _wrapped(TRAFFIC, info_key="anomaly")
    _, a = flat.reset(seed=2)
    _, b = nested.reset(seed=2)
    for _ in range(WINDOW + 1):
        assert not set(INFO_KEYS) & set(b) and set(b["anomaly"]) == {k.removeprefix("anomaly_") for k in INFO_KEYS}
        assert {k.removeprefix("anomaly_"): a[k] for k in INFO_KEYS} == b["anomaly"]
        a, b = flat.step(1)[4], nested.step(1)[4]
    with pytest.raises(KeyError, match="give it another info_key"):
        AnomalyScoreWrapper(nested, CVM(), threshold=1.0, info_key="anomaly").reset(seed=0)
    with pytest.raises(ValueError, match="info_key"):
        _wrapped(TRAFFIC, info_key="")
