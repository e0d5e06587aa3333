"""A learned ego with and without the alarm channel: DQN on ``saber/AnomalyHighway-v0``, then the closed loop.

    python benchmarks/rl_ego.py --checkpoint RUN --alarm ALARM.json [--steps 60000] [--seeds 0 1 2]
                                [--episodes 20] [--calibration-hours 3] [--workers 2] [--out out/rl_ego]

For each seed, two stable-baselines3 DQN policies (``pip install -e '.[rl]'``) train for the same
``--steps`` environment steps on the task: one sees the detector's calibrated alarms and scores
(``--checkpoint``'s detector, ``--alarm``'s rule, e.g. a ``closed-loop --out`` folder's
``alarm.json``), the other the same observation with those columns 0. Both are then driven in
the closed loop beside the rule-based reactive ego, on the same episodes (``--seed`` of the
closed loop 0, its own streams), warned by the same detector's alarms at the rule's budget.
Printed per ego: collisions unwarned / warned / oracle, mean speed (progress) and the shares of
drives below 1 s and 1.5 s TTC; the target (the policy with the alarm channel collides less
than the one without at equal progress) is reported, not asserted. The policies train
``--workers`` at a time, one torch thread each; the training wall time per policy is printed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from policies.ego import ReactiveEgo
from saber_sim.cli import run_reporting_errors
from saber_sim.online.alarms import AlarmRule
from saber_sim.online.closed_loop import closed_loop_compare
from saber_sim.online.closed_loop.report import closed_loop_markdown, write_outputs
from saber_sim.online.rl import TASK_ID, LearnedEgo, alarmed_task, score_scale
from saber_sim.runs import detector_and_preset
from saber_sim.util.backends import Backend, run_tasks
from saber_sim.util.errors import UserError


def train(checkpoint: str, alarm: str, channel: bool, seed: int, steps: int, path: Path) -> float:
    """Train a DQN policy for ``steps`` steps of the task (with the alarm channel or blind), save it to ``path``;
    returns its wall time [s]. Runs in a worker process: one torch thread."""
    import gymnasium as gym
    from stable_baselines3 import DQN

    torch.set_num_threads(1)
    detector, preset = detector_and_preset(checkpoint)
    env = alarmed_task(detector, AlarmRule.load(alarm), preset=preset) if channel else gym.make(TASK_ID, preset=preset)
    model = DQN(
        "MlpPolicy",
        env,
        seed=seed,
        learning_rate=5e-4,
        buffer_size=50_000,
        learning_starts=1_000,
        batch_size=64,
        gamma=0.95,
        train_freq=4,
        target_update_interval=500,
        exploration_fraction=0.3,
        policy_kwargs={"net_arch": [128, 128]},
        verbose=0,
    )
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    model.save(path)
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="the detector's run")
    ap.add_argument("--alarm", required=True, help="its alarm rule (alarm.json of a closed-loop output)")
    ap.add_argument("--steps", type=int, default=60_000, help="environment steps per policy")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--episodes", type=int, default=20, help="closed-loop anomaly episodes per class")
    ap.add_argument("--calibration-hours", type=float, default=3.0)
    ap.add_argument("--normal-hours", type=float, default=1.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="out/rl_ego")
    args = ap.parse_args()
    if args.steps < 1000:
        raise UserError(f"--steps must be >= 1000 (DQN starts learning after 1000), got {args.steps}")
    torch.set_num_threads(1)
    detector, preset = detector_and_preset(args.checkpoint)
    rule = AlarmRule.load(args.alarm)
    rule.check_for(detector, preset.id)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from stable_baselines3 import DQN

    plan = [(seed, channel) for seed in args.seeds for channel in (True, False)]
    names = [f"dqn_{'alarm' if channel else 'blind'}_seed{seed}" for seed, channel in plan]
    tasks = [(args.checkpoint, args.alarm, c, s, args.steps, out / f"{n}.zip") for (s, c), n in zip(plan, names)]
    egos = [ReactiveEgo()]
    for (_, channel), name, wall in zip(plan, names, run_tasks(train, tasks, Backend(workers=args.workers))):
        print(f"{name}: {args.steps} steps in {wall / 60:.1f} min", flush=True)
        path = out / f"{name}.zip"
        egos.append(LearnedEgo(DQN.load(path), name, channel, score_scale(rule), source=path))
    report = closed_loop_compare(
        [detector],
        preset,
        preset.behaviours,
        episodes_per_class=args.episodes,
        calibration_hours=args.calibration_hours,
        normal_hours=args.normal_hours,
        rates=[rule.false_alarms_per_hour],
        alarms=[rule],
        egos=egos,
        workers=args.workers,
        progress=True,
    )[0]
    write_outputs([report], out / "closed_loop", overwrite=True)
    print(closed_loop_markdown(report))
    print("| ego | collisions unwarned / warned / oracle [%] | mean speed warned [m/s] | TTC < 1 s / < 1.5 s [%] |")
    print("|---|---|---|---|")
    for name in report["egos"]:
        e = report["overall"][name]
        collisions = " / ".join(f"{100 * e[w]['collision_rate']:.0f}" for w in ("unwarned", "alarms", "oracle"))
        print(
            f"| {name} | {collisions} | "
            f"{e['alarms']['mean_speed']:.1f} | {100 * e['alarms']['ttc_below_1']:.0f} / "
            f"{100 * e['alarms']['ttc_below_1_5']:.0f} |"
        )
    (out / "summary.json").write_text(json.dumps({n: report["overall"][n] for n in report["egos"]}, indent=2))


if __name__ == "__main__":
    sys.exit(run_reporting_errors("rl_ego.py", main))
