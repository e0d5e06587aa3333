"""Closed-loop evaluation: an ego that reacts to the online anomaly flag against one that does not.

Each episode is a scene of the preset (:func:`~saber_sim.data.generator.scene_config`: the
layout's two drivers, one of them the acting vehicle in anomaly scenes) plus
``background_vehicles`` normal drivers and the agent-controlled ego of
:class:`~envs.divided_highway.DividedHighwayEnv` (``"ego": "agent"``, eastbound, outer lane),
run through :class:`~saber_sim.online.AnomalyScoreWrapper` with the detector. The same episode
(same scene config and env seed, so the same initial positions) is run twice, once with
:class:`~policies.ego.ReactiveEgo` fed the wrapper's ``vehicle_scores`` and threshold, once with
:class:`~policies.ego.PassiveEgo`. Episode ``i`` of the run draws its scene and env seed from
the ``i``-th child of ``SeedSequence([CLOSED_LOOP_STREAM, seed])`` (normal episodes first, then
each class in order), a stream apart from any dataset's ``SeedSequence(seed)``.

Definitions (per mode, "reactive" and "passive"; dt is the policy step [s]):

* **flag** at step t: the wrapper's ``anomaly_flag``, AS_t > threshold, AS_t the max causal
  score over the other vehicles (the ego does not score itself: ``score_ego=False``).
* **detection delay** [s] of an anomaly episode: ``t_d - onset``, ``t_d = t * dt`` of the first
  step with ``t * dt >= onset`` that is flagged while the frame's ground-truth label is not
  normal (abnormal, or the ignore band right after onset); the flagging vehicle may be any
  vehicle. No such step: missed. Reported as the detected fraction and the mean delay over
  detected episodes.
* **false alarms per hour**: on normal episodes, the number of rising edges of the flag (a
  flagged step after an unflagged one, or a flagged first step) over the hours driven
  (steps * dt / 3600, pooled over episodes).
* **collision rate**: share of episodes in which the ego crashed (the episode ends there).
* **TTC** [s] at a step: :func:`policies.ego.ttc_ahead`, bumper gap to the nearest vehicle ahead
  in the ego's lane over the closing speed, infinite when not closing. Per episode its minimum
  over the steps; reported as the minimum over episodes (``min_ttc``) and the mean of the
  finite per-episode minima (``mean_min_ttc``); None when never closing.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import numpy as np
import pandas as pd

from envs.divided_highway import DividedHighwayEnv
from policies.ego import PassiveEgo, ReactiveEgo, ttc_ahead
from saber_sim.data.generator import base_config, generate_tables, scene_config
from saber_sim.data.presets import Preset, customise
from saber_sim.data.schema import NORMAL
from saber_sim.evaluation import plain
from saber_sim.models.base import Detector
from saber_sim.online import AnomalyScoreWrapper
from saber_sim.scoring import score_table

FORMAT = "saber-sim-closed-loop-v1"
#: first entropy word of the episodes' SeedSequence, so they never repeat a dataset's episodes
CLOSED_LOOP_STREAM = int.from_bytes(b"closed-loop", "big")
#: [m/s] the ego's DiscreteMetaAction target speeds: low enough that slowing down is a real reaction
TARGET_SPEEDS = tuple(float(v) for v in range(0, 35, 5))
MODES = ("reactive", "passive")


def episode_plan(
    preset: Preset, behaviours: Sequence[str], episodes_per_class: int, normal_episodes: int, seed: int
) -> list[tuple[str, dict, int]]:
    """``(behaviour, scene config, env seed)`` of every episode: normal ones first, then each class."""
    if episodes_per_class < 1 or normal_episodes < 0:
        raise ValueError(
            f"need episodes per class >= 1 and normal episodes >= 0, got {episodes_per_class} and {normal_episodes}"
        )
    kinds = ["normal"] * normal_episodes + [b for b in behaviours for _ in range(episodes_per_class)]
    plan = []
    for behaviour, child in zip(kinds, np.random.SeedSequence([CLOSED_LOOP_STREAM, seed]).spawn(len(kinds))):
        rng = np.random.default_rng(child)
        config = scene_config(preset, behaviour, rng)
        plan.append((behaviour, config, int(rng.integers(2**31 - 1))))
    return plan


def run_episode(wrapper: AnomalyScoreWrapper, ego: PassiveEgo, config: dict, env_seed: int) -> dict:
    """One episode with ``ego`` driving; its start hash, flags, detection delay [s], crash and min TTC [s]."""
    _, info = wrapper.reset(seed=env_seed, options={"config": config})
    env = wrapper.unwrapped
    dt = 1.0 / config["policy_frequency"]
    start = np.array([[*v.position, v.speed] for v in env.road.vehicles]).round(9)
    onset = config["scene"]["onset"] if config["scene"]["behaviour"] is not None else None
    flags, min_ttc, delay, t, done = [], float("inf"), None, 0, False
    while True:
        flags.append(bool(info["anomaly_flag"]))
        min_ttc = min(min_ttc, ttc_ahead(env.road, env.vehicle))
        if (
            delay is None
            and onset is not None
            and t * dt >= onset - 1e-9
            and flags[-1]
            and info["anomaly_label"] != NORMAL
        ):
            delay = t * dt - onset
        if done:
            break
        action = ego.act(wrapper, info["vehicle_scores"], wrapper.threshold)
        _, _, terminated, truncated, info = wrapper.step(action)
        t += 1
        done = terminated or truncated
    rising = int(np.sum(np.diff(np.r_[False, flags].astype(int)) == 1))
    return {
        "steps": len(flags),
        "hours": len(flags) * dt / 3600.0,
        "onset": onset,
        "detection_delay": delay,
        "false_alarms": rising,
        "crashed": bool(env.vehicle.crashed),
        "min_ttc": min_ttc,
        "start": hashlib.sha256(start.tobytes()).hexdigest()[:16],
    }


def closed_loop_eval(
    detector: Detector,
    preset: Preset,
    behaviours: Sequence[str],
    episodes_per_class: int = 5,
    normal_episodes: int = 5,
    seed: int = 0,
    background_vehicles: int = 4,
    threshold: float | None = None,
) -> dict:
    """Run every planned episode with the reactive and the passive ego; the JSON-ready report.

    ``threshold`` [m] flags AS_t (None: ``detector.threshold_``). The report holds the run's
    settings, one summary per mode for each class (``classes``), the normal episodes
    (``normal``) and all anomaly episodes pooled (``overall``, with the normal episodes'
    false alarms), and every episode's record (``episodes``); definitions in the module docstring.
    """
    plan = episode_plan(preset, behaviours, episodes_per_class, normal_episodes, seed)
    base = {
        **base_config(preset),
        "ego": "agent",
        "background_vehicles": int(background_vehicles),
        "action": {"type": "DiscreteMetaAction", "target_speeds": list(TARGET_SPEEDS)},
    }
    wrapper = AnomalyScoreWrapper(
        DividedHighwayEnv(config=base), detector, threshold=threshold, block=preset.block, score_ego=False
    )
    egos = {"reactive": ReactiveEgo(), "passive": PassiveEgo()}
    records = []
    for i, (behaviour, scene, env_seed) in enumerate(plan):
        for mode, ego in egos.items():
            rec = run_episode(wrapper, ego, {**base, **scene}, env_seed)
            records.append({"episode": i, "behaviour": behaviour, "mode": mode, "env_seed": env_seed, **rec})
    wrapper.close()
    df = pd.DataFrame(records)
    normal = _modes(df[df["behaviour"] == "normal"])
    pooled = _modes(df[df["behaviour"] != "normal"])
    report = {
        "format": FORMAT,
        "model": detector.name,
        "threshold": wrapper.threshold,
        "preset": preset.id,
        "seed": seed,
        "background_vehicles": int(background_vehicles),
        "episodes_per_class": episodes_per_class,
        "normal_episodes": normal_episodes,
        "dt": 1.0 / preset.policy_frequency,
        "classes": {b: _modes(df[df["behaviour"] == b]) for b in behaviours},
        "normal": normal,
        "overall": {m: {**pooled[m], "false_alarms_per_hour": normal[m]["false_alarms_per_hour"]} for m in MODES},
        "episodes": records,
    }
    return plain(report)


def _modes(df: pd.DataFrame) -> dict:
    return {mode: _summary(df[df["mode"] == mode]) for mode in MODES}


def _summary(df: pd.DataFrame) -> dict:
    """One mode's figures over some episodes (definitions in the module docstring)."""
    ttc = df["min_ttc"].to_numpy(float)
    finite = ttc[np.isfinite(ttc)]
    delays = df["detection_delay"].dropna().to_numpy(float)
    hours = float(df["hours"].sum())
    has_onset = df["onset"].notna().any()
    return {
        "episodes": int(len(df)),
        "detected": float(len(delays) / len(df)) if has_onset else None,
        "detection_delay": float(delays.mean()) if len(delays) else None,
        "false_alarms_per_hour": None if has_onset or hours == 0 else float(df["false_alarms"].sum() / hours),
        "collision_rate": float(df["crashed"].mean()) if len(df) else None,
        "min_ttc": float(ttc.min()) if len(ttc) else None,
        "mean_min_ttc": float(finite.mean()) if len(finite) else None,
    }


def closed_loop_markdown(report: dict) -> str:
    """The report as a Markdown table: one row per class, normal and overall; cells ``reactive / passive``."""
    cols = [
        ("detected", "detected [%]", 100.0),
        ("detection_delay", "delay [s]", 1.0),
        ("false_alarms_per_hour", "false alarms [1/h]", 1.0),
        ("collision_rate", "collisions [%]", 100.0),
        ("min_ttc", "min TTC [s]", 1.0),
        ("mean_min_ttc", "mean min TTC [s]", 1.0),
    ]

    def cell(r: dict, key: str, scale: float) -> str:
        return " / ".join("n/a" if r[m][key] is None else f"{r[m][key] * scale:.1f}" for m in MODES)

    rows = [(b, s) for b, s in report["classes"].items()] + [
        ("normal", report["normal"]),
        ("overall", report["overall"]),
    ]
    head = ["class", "episodes"] + [name for _, name, _ in cols]
    lines = [
        f"## Closed loop: {report['model']} on {report['preset']} (threshold {report['threshold']:.3g} m, "
        f"{report['background_vehicles']} background vehicles, seed {report['seed']})\n",
        "Cells: reactive / passive ego.\n",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for name, s in rows:
        lines.append(
            "| "
            + " | ".join([name, str(s["reactive"]["episodes"])] + [cell(s, key, scale) for key, _, scale in cols])
            + " |"
        )
    return "\n".join(lines) + "\n"


def causal_threshold(detector: Detector, preset: Preset, seed: int = 0, episodes: int | None = None) -> float:
    """Set and return ``detector.threshold_`` [m] for the online flag from normal validation episodes.

    ``episodes`` (default ``preset.val_episodes``) normal episodes are generated from ``seed``;
    the threshold is the ``1 - detector.false_alarm_rate`` quantile of their causal frame
    scores (the wrapper's score, see :mod:`saber_sim.online`): a threshold set on offline
    scores is not calibrated for the online score.
    """
    val_preset = customise(
        preset,
        train_episodes=0,
        test_normal_episodes=0,
        test_per_class=0,
        val_episodes=episodes if episodes is not None else preset.val_episodes,
    )
    val = generate_tables(val_preset, seed, progress=False)["val"]
    frames, _ = score_table(detector, val, preset.dt, causal=True)
    s = frames["score"].to_numpy(float)
    s = s[np.isfinite(s)]
    if not len(s):
        raise ValueError(f"no scorable validation frames in {preset.id}: episodes shorter than the window?")
    detector.threshold_ = float(np.quantile(s, 1.0 - detector.false_alarm_rate))
    return detector.threshold_


#: normal episodes that calibrate the online threshold of a stress run (its preset has no val split)
STRESS_CALIBRATION_EPISODES = 16


def closed_loop_section(run) -> dict:
    """A stress report section (:data:`saber_sim.stress.REPORT_SECTIONS`): :func:`closed_loop_eval` of a stress run.

    ``run`` is a :class:`saber_sim.stress.StressRun`: its detector (threshold recalibrated on
    causal scores of normal episodes), its plug-in behaviour as the only class, its episode
    counts, and its episode entropy as seed.
    """
    causal_threshold(run.detector, run.preset, seed=run.entropy, episodes=STRESS_CALIBRATION_EPISODES)
    return closed_loop_eval(
        run.detector,
        run.preset,
        (run.behaviour.name,),
        run.preset.test_per_class,
        run.preset.test_normal_episodes,
        seed=run.entropy,
    )


def register_stress_section() -> None:
    """Add the ``"closed_loop"`` section to every later stress report (``saber-sim stress --closed-loop``).

    Opt-in: it runs two closed-loop episodes (reactive, passive) per stress episode.
    """
    from saber_sim.stress import REPORT_SECTIONS

    REPORT_SECTIONS["closed_loop"] = closed_loop_section
