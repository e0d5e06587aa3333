"""The closed-loop report: operating curve, safety curve, per-class safety of every ego, Markdown and plots.

Definitions of every figure: :mod:`saber_sim.online.closed_loop`.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from saber_sim.online.alarms import MIN_EVENTS, AlarmRule
from saber_sim.online.closed_loop.drive import Drive, Setup
from saber_sim.online.closed_loop.measures import alarms_raised, detections, hours_of
from saber_sim.online.closed_loop.summary import (
    SUMMARY_BUDGETS,
    by_delay,
    compare,
    delay_check,
    episodes_to_separate,
    figure,
)
from saber_sim.util.atomic import Outputs, atomic_dir, check_output_dir, write_text
from saber_sim.util.errors import UserError
from saber_sim.util.figures import new_figure, save_figure
from saber_sim.util.jsonable import plain

FORMAT = "saber-sim-closed-loop-v3"
DANGER_COLLISIONS = 0.25  #: a class is dangerous when the unwarned ego collides in at least this share
DANGER_TTC = 0.5  #: or its min TTC is below 1 s in at least this share of the drives
AVOIDABLE = 1 / 3  #: a dangerous class is avoidable when the oracle collides at most this share as often
LINE_STYLES = ("-", "--", ":", "-.")  #: the safety curve's line per alarm delay, in order
OUTPUTS = ("closed_loop.json", "closed_loop.md", "alarm.json", "operating_curve.png", "safety_curve.png")


def build_report(
    setup: Setup,
    which: int,
    behaviours: Sequence[str],
    drives: Mapping,
    rules: Mapping[float, AlarmRule | None],
    rate: float,
    seed: int,
    episodes_per_class: int,
) -> dict:
    """The JSON-ready closed-loop report of detector ``which`` (:func:`saber_sim.online.closed_loop.closed_loop_eval`).

    ``drives``: ``calibration`` and ``normal`` (unwarned, recorded), and per ego name ``unwarned``,
    ``oracle`` and ``alarms[delay][budget]``, each in anomaly-episode order.
    """
    dt = setup.preset.dt
    egos = list(drives["unwarned"])
    first = drives["unwarned"][egos[0]]
    normal_hours = hours_of(drives["normal"])
    delays = sorted(drives["alarms"][egos[0]])
    curve, detected_at = [], {}  # detected_at: per budget, each anomaly drive's detection delay
    for r, rule in sorted(rules.items()):
        if rule is None:
            curve.append({"false_alarms_per_hour": r, "detected": None, "needs_calibration_hours": MIN_EVENTS / r})
            continue
        delays_r = detected_at[r] = detections(first, rule.in_alarm, dt, which)
        curve.append(
            {
                "false_alarms_per_hour": r,
                "measured_false_alarms_per_hour": alarms_raised(drives["normal"], rule, which) / normal_hours,
                **_detection(first, delays_r),
                "detected_by_class": {b: _detection_of(first, delays_r, b)["detected"] for b in behaviours},
                "reference": rule.reference,
                "threshold": rule.threshold,
                "safety": {
                    name: {
                        str(d): _warned_summary(drives, name, drives["alarms"][name][d][r], None)
                        for d in delays
                        if r in drives["alarms"][name][d]
                    }
                    for name in egos
                },
            }
        )
    rule = rules[rate]
    classes = {b: _class_summary(drives, egos, rate, first, detected_at[rate], b) for b in behaviours}
    overall = _class_summary(drives, egos, rate, first, detected_at[rate], None)
    dangerous = [b for b, c in classes.items() if _dangerous(c[egos[0]]["unwarned"])]
    budgets = [r for r in sorted(rules) if rules[r] is not None and SUMMARY_BUDGETS[0] <= r <= SUMMARY_BUDGETS[1]]
    episodes = [
        d.to_json() | {"ego": name, "warning": warning}
        for name in egos
        for warning, run in (("unwarned", drives["unwarned"][name]), ("oracle", drives["oracle"][name]))
        for d in run
    ] + [
        d.to_json() | {"ego": name, "warning": "alarms", "alarm_delay_s": delay, "false_alarms_per_hour": r}
        for name in egos
        for delay in delays
        for r, run in sorted(drives["alarms"][name][delay].items())
        for d in run
    ]
    report = {"seed": seed, "egos": egos, "alarm_delays_s": delays, "summary_budgets": budgets, "episodes": episodes}
    samples = {name: by_delay(report, name) for name in egos}
    summary = {name: _summary(report, samples[name]) for name in egos}
    return plain(
        {
            "format": FORMAT,
            "model": setup.detectors[which].name,
            "preset": setup.preset.id,
            "seed": seed,
            "background_vehicles": setup.background_vehicles,
            "episodes_per_class": episodes_per_class,
            "egos": egos,
            "alarm_delays_s": delays,
            "false_alarms_per_hour": rule.false_alarms_per_hour,  # the budget of the rule the egos were warned by
            "alarm": rule.to_dict(),
            "calibration": {"episodes": len(drives["calibration"]), "hours": hours_of(drives["calibration"])},
            "normal": {
                "episodes": len(drives["normal"]),
                "hours": normal_hours,
                "false_alarms_per_hour": alarms_raised(drives["normal"], rule, which) / normal_hours,
            },
            "operating_curve": curve,
            "summary_budgets": budgets,
            "summary": summary,
            "delay_check": {name: delay_check(report, name, samples[name]) for name in egos},
            "classes": classes,
            "overall": overall,
            "avoided_share": overall[egos[0]]["avoided_share"],
            "dangerous_classes": dangerous,
            "episodes": episodes,
        }
    )


def _detection(drives: Sequence[Drive], delays: Sequence[float | None]) -> dict:
    started = [delay for d, delay in zip(drives, delays) if d.started]
    hit = [delay for delay in started if delay is not None]
    return {
        "detected": len(hit) / len(started) if started else None,
        "mean_delay_s": float(np.mean(hit)) if hit else None,
    }


def _pick(drives: Sequence[Drive], behaviour: str | None) -> list[int]:
    return [i for i, d in enumerate(drives) if behaviour is None or d.behaviour == behaviour]


def _detection_of(drives: Sequence[Drive], delays: Sequence[float | None], behaviour: str | None) -> dict:
    """:func:`_detection` of the drives of ``behaviour`` (None: all)."""
    pick = _pick(drives, behaviour)
    return _detection([drives[i] for i in pick], [delays[i] for i in pick])


def _warned_summary(drives: Mapping, name: str, warned: Sequence[Drive], behaviour: str | None) -> dict:
    """Safety of ``warned`` drives of ego ``name``, their own detection and the share of avoidable collisions
    they avoid."""
    pick = _pick(warned, behaviour)
    own = [warned[i] for i in pick]
    p = _collision_rate([drives["unwarned"][name][i] for i in pick])
    o = _collision_rate([drives["oracle"][name][i] for i in pick])
    r = _collision_rate(own)
    return {
        **_safety(own),
        **_detection(own, [d.detection_delay for d in own]),
        "avoided_share": (p - r) / (p - o) if p is not None and p - o > 0 else None,
    }


def _class_summary(
    drives: Mapping,
    egos: Sequence[str],
    rate: float,
    first: Sequence[Drive],
    detected: Sequence[float | None],
    behaviour: str | None,
) -> dict:
    """The drives of ``behaviour`` (None: all) at budget ``rate``, whose rule detects ``first`` after ``detected``."""
    pick = _pick(first, behaviour)
    out = {
        "episodes": len(pick),
        "started": sum(first[i].started for i in pick),
        **_detection_of(first, detected, behaviour),
    }
    for name in egos:
        out[name] = {
            "unwarned": _safety([drives["unwarned"][name][i] for i in pick]),
            "oracle": _safety([drives["oracle"][name][i] for i in pick]),
            "alarms": _warned_summary(
                drives, name, drives["alarms"][name][min(drives["alarms"][name])][rate], behaviour
            ),
        }
        out[name]["avoided_share"] = out[name]["alarms"]["avoided_share"]
    return out


def _collision_rate(drives: Sequence[Drive]) -> float | None:
    return float(np.mean([d.crashed for d in drives])) if drives else None


def _safety(drives: Sequence[Drive]) -> dict:
    ttc = np.array([d.min_ttc for d in drives], float)
    return {
        "collision_rate": _collision_rate(drives),
        "min_ttc": float(np.median(ttc)) if len(ttc) else None,
        "ttc_below_1": float(np.mean(ttc < 1.0)) if len(ttc) else None,
        "ttc_below_1_5": float(np.mean(ttc < 1.5)) if len(ttc) else None,
        "mean_speed": float(np.mean([d.mean_speed for d in drives])) if drives else None,
    }


def endangered(collision_rate: float | None, ttc_below_1: float | None) -> bool:
    """Whether drives with these shares of collisions and of min TTC below 1 s endanger the ego."""
    return (collision_rate or 0.0) >= DANGER_COLLISIONS or (ttc_below_1 or 0.0) >= DANGER_TTC


def avoidable(unwarned_collisions: float | None, oracle_collisions: float | None) -> bool:
    """Whether the oracle's collision rate is at most :data:`AVOIDABLE` of the unwarned one (which is > 0)."""
    return bool(unwarned_collisions) and (oracle_collisions or 0.0) <= AVOIDABLE * unwarned_collisions + 1e-9


def _dangerous(unwarned: dict) -> bool:
    return endangered(unwarned["collision_rate"], unwarned["ttc_below_1"])


def _summary(report: Mapping, samples: np.ndarray) -> dict:
    """Per alarm delay, the summary figure of one ego from its :func:`~saber_sim.online.closed_loop.summary.by_delay`
    samples."""
    budgets = list(report["summary_budgets"])
    return {str(d): {**figure(samples[:, i]), "budgets": budgets} for i, d in enumerate(report["alarm_delays_s"])}


# -- Markdown ---------------------------------------------------------------------------------
def closed_loop_markdown(report: dict) -> str:
    """The report as Markdown: the operating and safety curves, the summary figures, then every class per ego."""
    cal, normal, egos = report["calibration"], report["normal"], report["egos"]
    delays = report["alarm_delays_s"]
    head = " | ".join(f"{name}: collisions [%] / avoided" for name in egos)
    lines = [
        f"## Closed loop: {report['model']} on {report['preset']} (seed {report['seed']}, "
        f"{report['background_vehicles']} background vehicles)\n",
        f"Alarms: per-vehicle CUSUM calibrated on {cal['hours']:.2f} h of normal driving ({cal['episodes']} "
        f"episodes); false alarms measured on {normal['hours']:.2f} h more ({normal['episodes']} episodes). "
        f"Warned egos get the alarms {delays[0]:g} s late.\n",
        f"| budget [1/h] | measured false alarms [1/h] | detected [%] | mean delay [s] | {head} |",
        "|---|---|---|---|" + "---|" * len(egos),
    ]
    for p in report["operating_curve"]:
        if p["detected"] is None and p.get("needs_calibration_hours"):
            lines.append(
                f"| {p['false_alarms_per_hour']:g} | needs {p['needs_calibration_hours']:.3g} h of calibration | | |"
                + " |" * len(egos)
            )
            continue
        cells = [
            f"{_pct(s['collision_rate'])} / {_pct(s['avoided_share'])}"
            for s in (p["safety"][name][str(delays[0])] for name in egos)
        ]
        lines.append(
            f"| {p['false_alarms_per_hour']:g} | {_f(p['measured_false_alarms_per_hour'])} | "
            f"{_pct(p['detected'])} | {_f(p['mean_delay_s'], 2)} | " + " | ".join(cells) + " |"
        )
    lines += ["", _summary_line(report)]
    lines += _by_class_lines(report)
    lines += [
        "",
        f"Egos at {report['false_alarms_per_hour']:g} false alarm(s) per hour (measured "
        f"{report['normal']['false_alarms_per_hour']:.2f}): collisions [%] unwarned / warned by the alarms / oracle, "
        "share of drives with min TTC < 1.5 s [%] in the same order, median min TTC [s] unwarned, detected [%] and "
        "mean delay [s] of the warned ego's own drives, avoided share.\n",
        "| class | ego | episodes | collisions [%] | TTC < 1.5 s [%] | median min TTC [s] | detected [%] | delay [s] | "
        "avoided |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for cls, c in [*report["classes"].items(), ("overall", report["overall"])]:
        mark = " (dangerous)" if cls in report["dangerous_classes"] else ""
        for name in egos:
            e = c[name]
            runs = (e["unwarned"], e["alarms"], e["oracle"])
            lines.append(
                f"| {cls}{mark} | {name} | {c['episodes']} | {' / '.join(_pct(s['collision_rate']) for s in runs)} "
                f"| {' / '.join(_pct(s['ttc_below_1_5']) for s in runs)} | {_f(e['unwarned']['min_ttc'], 2)} "
                f"| {_pct(e['alarms']['detected'])} | {_f(e['alarms']['mean_delay_s'], 2)} "
                f"| {_pct(e['avoided_share'])} |"
            )
    return "\n".join(lines) + "\n"


def comparison_markdown(reports: Sequence[dict]) -> str:
    """The detectors of one comparison ranked by their summary figures (alarms on time), then every pair's paired
    difference on the same episodes with how many times the episodes would tell the pair apart."""
    ranked = sorted(reports, key=lambda r: -(r["summary"][r["egos"][0]]["0.0"]["avoided_share"] or -1))
    lines = ["## Ranking by the summary figure (alarms on time)\n", "| model | summary [%] (95 % interval) |"]
    lines.append("|---|---|")
    for rep in ranked:
        s = rep["summary"][rep["egos"][0]]["0.0"]
        lines.append(f"| {rep['model']} | {_pct(s['avoided_share'])} ({_interval(s['ci95'])}) |")
    lines += [
        "",
        "| pair | difference [points] (95 % interval, paired) | apart | episodes to tell apart [x this run's] |",
        "|---|---|---|---|",
    ]
    for c in compare(ranked):
        factor = episodes_to_separate(c)
        lines.append(
            f"| {c['first']} minus {c['second']} | {_pct(c['difference'])} ({_interval(c['ci95'])}) | "
            f"{'yes' if c['apart'] else 'no'} | {'n/a' if factor is None else f'{factor:.1f}'} |"
        )
    return "\n".join(lines) + "\n"


def _summary_line(report: dict) -> str:
    lo, hi = (report["summary_budgets"] or [None])[0], (report["summary_budgets"] or [None])[-1]
    parts = []
    for name, figures in report["summary"].items():
        for delay, s in figures.items():
            ci = s["ci95"]
            interval = f" (95 % interval {_pct(ci[0])}-{_pct(ci[1])})" if ci else ""
            parts.append(f"{name}, alarms {float(delay):g} s late: {_pct(s['avoided_share'])} %{interval}")
    span = f"{lo:g}-{hi:g} per hour" if lo is not None else "no budget"
    checks = [
        f"{name}, {c['earlier_s']:g} s minus {c['later_s']:g} s late: {_pct(c['difference'])} points "
        f"(95 % interval {_interval(c['ci95'])}{', lower when late' if c['apart'] and c['ci95'][0] > 0 else ''})"
        for name, pairs in report.get("delay_check", {}).items()
        for c in pairs
    ]
    check = f"Paired differences of the summary: {'; '.join(checks)}.\n" if checks else ""
    return f"Mean avoided share over the budgets {span}: " + "; ".join(parts) + ".\n" + ("\n" + check if check else "")


def _interval(ci: Sequence[float] | None) -> str:
    return "n/a" if ci is None else f"{_pct(ci[0])}-{_pct(ci[1])}"


def _by_class_lines(report: dict) -> list[str]:
    """The operating curve's detected share per class: one row per class, one column per budget."""
    points = [p for p in report["operating_curve"] if p.get("detected_by_class")]
    if not points:
        return []
    lines = [
        "",
        "Detected [%] per class at each budget (unwarned drives):\n",
        "| class | " + " | ".join(f"{p['false_alarms_per_hour']:g}/h" for p in points) + " |",
        "|---|" + "---|" * len(points),
    ]
    for name in report["classes"]:
        lines.append(f"| {name} | " + " | ".join(_pct(p["detected_by_class"][name]) for p in points) + " |")
    return lines


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.0f}"


def _f(x: float | None, digits: int = 1) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


# -- plots ------------------------------------------------------------------------------------
def plot_operating_curve(reports: Sequence[dict], path: str | os.PathLike) -> Path:
    """Detected share and mean delay against measured false alarms per hour, one line per report (model)."""
    fig = new_figure(6.4, 5.2)
    ax_d, ax_t = fig.subplots(2, 1, sharex=True)
    fig.subplots_adjust(left=0.12, right=0.97, top=0.97, bottom=0.1)
    for rep in reports:
        pts = [p for p in rep["operating_curve"] if p["detected"] is not None]
        x = [max(p["measured_false_alarms_per_hour"], 1e-2) for p in pts]
        ax_d.plot(x, [100 * p["detected"] for p in pts], marker="o", label=rep["model"])
        ax_t.plot(x, [p["mean_delay_s"] if p["mean_delay_s"] is not None else np.nan for p in pts], marker="o")
    ax_d.set_xscale("log")
    ax_d.set_ylabel("anomaly episodes detected [%]")
    ax_d.set_ylim(0, 100)
    ax_d.legend()
    ax_t.set_ylabel("mean detection delay [s]")
    ax_t.set_xlabel("false alarms per hour of normal driving (measured)")
    for ax in (ax_d, ax_t):
        ax.grid(True, which="both", alpha=0.3)
    return save_figure(fig, path)


def plot_safety_curve(reports: Sequence[dict], path: str | os.PathLike) -> Path:
    """Collisions and avoided share of each warned ego against the alarm budget, one line per model, ego and delay."""
    fig = new_figure(6.4, 5.2)
    ax_c, ax_a = fig.subplots(2, 1, sharex=True)
    fig.subplots_adjust(left=0.12, right=0.97, top=0.97, bottom=0.1)
    lines = [(rep, name) for rep in reports for name in rep["egos"]]
    for colour, (rep, name) in enumerate(lines):  # a colour per model and ego, a line style per delay
        pts = [p for p in rep["operating_curve"] if p["detected"] is not None]
        for i, delay in enumerate(rep["alarm_delays_s"]):
            late = [p for p in pts if str(delay) in p["safety"][name]]
            x = [p["false_alarms_per_hour"] for p in late]
            runs = [p["safety"][name][str(delay)] for p in late]
            label = f"{rep['model']}, {name}" + (f", {delay:g} s late" if delay else "")
            look = {"marker": "o", "linestyle": LINE_STYLES[i % len(LINE_STYLES)], "color": f"C{colour % 10}"}
            ax_c.plot(x, [100 * s["collision_rate"] for s in runs], label=label, **look)
            ax_a.plot(x, [100 * s["avoided_share"] if s["avoided_share"] is not None else np.nan for s in runs], **look)
    ax_c.set_xscale("log")
    ax_c.set_ylabel("collisions of the warned ego [%]")
    ax_c.legend(fontsize=7)
    ax_a.set_ylabel("avoidable collisions avoided [%]")
    ax_a.set_xlabel("alarm budget [false alarms per hour]")
    for ax in (ax_c, ax_a):
        ax.grid(True, which="both", alpha=0.3)
    return save_figure(fig, path)


# -- outputs ------------------------------------------------------------------------------------
def write_files(reports: Sequence[dict], folder: str | os.PathLike) -> list[Path]:
    """One report's or several detectors' outputs: ``closed_loop.json`` (a list with several), ``closed_loop.md``,
    ``alarm.json`` (one detector) or ``alarm-<model>-<i>.json``, and the two plots, each written atomically."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    one = len(reports) == 1
    doc = reports[0] if one else {"format": FORMAT, "reports": list(reports)}
    files = [
        write_text(folder / "closed_loop.json", json.dumps(doc, indent=2, allow_nan=False) + "\n"),
        write_text(
            folder / "closed_loop.md",
            "\n".join([*map(closed_loop_markdown, reports), *([] if one else [comparison_markdown(reports)])]),
        ),
        plot_operating_curve(reports, folder / "operating_curve.png"),
        plot_safety_curve(reports, folder / "safety_curve.png"),
    ]
    for i, rep in enumerate(reports):
        name = "alarm.json" if one else f"alarm-{i}-{rep['model']}.json"
        files.append(AlarmRule.from_dict(rep["alarm"]).save(folder / name))
    return files


def check_out(out: str | os.PathLike, overwrite: bool = False, inputs: Iterable[str | os.PathLike] = ()) -> Path:
    """The output-folder rule for a closed-loop output, checked before the long run (see :mod:`saber_sim.util.atomic`).

    ``inputs``: the files the run reads (checkpoint, alarm rule); an ``out`` holding one is refused.
    """
    return check_output_dir(out, overwrite, CLOSED_LOOP_OUTPUT, inputs=inputs)


def closed_loop_files(report: dict, folder: Path) -> list[Path]:
    """:func:`write_files` of a stress report's closed-loop section."""
    return write_files([report["closed_loop"]], folder)


def write_outputs(
    reports: Sequence[dict], out: str | os.PathLike, overwrite: bool = False, inputs: Iterable[str | os.PathLike] = ()
) -> Path:
    """The run's output folder, published whole: :func:`write_files` in a temporary folder, then moved in.

    An existing ``out`` is refused, or with ``overwrite`` replaced, and only if it is a
    closed-loop output (it holds a ``closed_loop.json`` of this format): never another folder.
    """
    with atomic_dir(check_out(out, overwrite, inputs)) as tmp:
        write_files(reports, tmp)
    return Path(out)


def read_reports(folder: str | os.PathLike) -> list[dict]:
    """The reports of a closed-loop output folder written by :func:`write_files`, one per detector."""
    folder = Path(folder)
    if not is_closed_loop_output(folder):
        raise UserError(
            f"{folder} holds no closed-loop report of format {FORMAT}: give the OUT folder of a closed-loop run "
            "of this version"
        )
    doc = json.loads((folder / "closed_loop.json").read_text())
    return list(doc["reports"]) if "reports" in doc else [doc]


def is_closed_loop_output(folder: Path) -> bool:
    """Whether ``folder`` holds a closed-loop report this version wrote."""
    try:
        return json.loads((folder / "closed_loop.json").read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


#: the files :func:`write_files` writes
#: what a closed-loop output folder holds: :data:`OUTPUTS`, and with several detectors one alarm rule each
CLOSED_LOOP_OUTPUT = Outputs(
    "closed-loop output", is_closed_loop_output, "|".join([*map(re.escape, OUTPUTS), r"alarm-\d+-[^/]+\.json"])
)
