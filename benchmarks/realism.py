"""Realism statistics of the normal training distribution (the figures behind the presets).

    python benchmarks/realism.py --data data/maad [--split train]

Prints the speed spread, lateral lane-keeping spread (SDLP), lane-change rate, the hardest
braking and the time-headway distribution of followers, for comparison with naturalistic highway data.
"""

from __future__ import annotations

import argparse

import numpy as np
import pandas as pd

from saber_sim.data.io import dataset_dt, dataset_geometry, read_dataset


def lane_offsets(df: pd.DataFrame, geometry) -> np.ndarray:
    """Signed distance [m] of each row to its lane centre."""
    centre = np.sign(df["y"]) * (geometry.divider_width / 2 + geometry.lane_width * (df["lane_id"] + 0.5))
    return (df["y"] - centre).to_numpy()


def lane_change_rate(df: pd.DataFrame, dt: float) -> float:
    """Lane changes per vehicle-minute (changes of the occupied lane id)."""
    g = df.sort_values("t").groupby(["episode_id", "vehicle_id"])["lane_id"]
    changes = g.apply(lambda s: int((s.diff().fillna(0) != 0).sum())).sum()
    return changes / (len(df) * dt / 60.0)


def time_headways(df: pd.DataFrame) -> np.ndarray:
    """[s] bumper-to-bumper gap over speed for each vehicle with a leader in its lane within 100 m."""
    out = []
    for _, frame in df.groupby(["episode_id", "t"]):
        for _, lane in frame.groupby(["lane_from", "lane_id"]):
            if len(lane) < 2:
                continue
            forward = np.sign(np.cos(lane["heading"].to_numpy()))
            s = lane["x"].to_numpy() * forward
            order = np.argsort(s)
            gaps = np.diff(s[order]) - 5.0
            speed = lane["speed"].to_numpy()[order][:-1]
            keep = (gaps < 100) & (speed > 1)
            out.extend(gaps[keep] / speed[keep])
    return np.asarray(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="train")
    args = ap.parse_args()
    df = read_dataset(args.data, (args.split,))[args.split]
    geometry = dataset_geometry(args.data)
    dt = dataset_dt(args.data)
    per_vehicle = df.groupby(["episode_id", "vehicle_id"])["speed"].mean()
    off = lane_offsets(df, geometry)
    sdlp = df.assign(off=off).groupby(["episode_id", "vehicle_id"])["off"].std().mean()
    th = time_headways(df)
    print(f"vehicles: {len(per_vehicle)}, vehicle-steps: {len(df)}")
    print(
        f"mean speed {per_vehicle.mean():.1f} m/s, spread between drivers (std) {per_vehicle.std():.2f} m/s "
        f"({100 * per_vehicle.std() / per_vehicle.mean():.0f} %)"
    )
    print(f"within-driver speed std {df.groupby(['episode_id', 'vehicle_id'])['speed'].std().mean():.2f} m/s")
    print(f"lateral lane-keeping spread (SDLP, mean per-vehicle std of the lane offset): {sdlp:.2f} m")
    print(f"lane changes: {lane_change_rate(df, dt):.2f} per vehicle-minute")
    acc = df.sort_values("t").groupby(["episode_id", "vehicle_id"])["speed"].diff() / dt
    print(
        f"hardest braking of any driver: {acc.min():.1f} m/s2 (p0.1 {acc.quantile(0.001):.2f}, "
        f"p99.9 {acc.quantile(0.999):.2f} m/s2)"
    )
    if len(th):
        q = np.percentile(th, [10, 50, 90])
        print(
            f"time headway of followers (<100 m): n={len(th)}, p10/median/p90 = {q[0]:.2f}/{q[1]:.2f}/{q[2]:.2f} s, "
            f"share below 0.8 s: {100 * (th < 0.8).mean():.1f} %"
        )


if __name__ == "__main__":
    main()
