"""`omnirace study report DIR`: the paper's Table I and Table II and its figures, from a study folder.

Per participant and interface the scored trials' race metrics are averaged (practice runs and incomplete trials
never count), and the questionnaires scored; the interfaces are then compared pairwise over the participants who
have both, overall and per group, with the Wilcoxon signed-rank test (tools/study/stats.py). Writes
`table1.md/.csv`, `table2.md/.csv`, `figure_trajectories.png`, `figure_tlx.png`, `figure_ueq.png`,
`results.json` into DIR/report (or --out).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.track import load_track
from services.pilot.evaluate import load_csv
from tools.study.folder import Interface, Study
from tools.study.questionnaires import (
    UEQ_NEUTRAL,
    Questionnaire,
    SheetError,
    TlxDimension,
    UeqScale,
    benchmark,
    score,
)
from tools.study.stats import describe, wilcoxon

A, B = Interface.GESTURE, Interface.RC  # V is the rank sum of gesture - rc > 0
RACE_MEASURES = (("lap_time_s", "Lap time (s)"), ("path_length_m", "Path length (m)"),
                 ("average_velocity_ms", "Average velocity (m/s)"))
TLX_LABELS = {TlxDimension.MENTAL: "Mental demand", TlxDimension.PHYSICAL: "Physical demand",
              TlxDimension.TEMPORAL: "Temporal demand", TlxDimension.PERFORMANCE: "Performance",
              TlxDimension.EFFORT: "Effort", TlxDimension.FRUSTRATION: "Frustration"}
ALL = "all"


@dataclass
class Data:
    """Per measure, per participant, per interface: one value."""

    values: dict[str, dict[str, dict[Interface, float]]] = field(default_factory=dict)
    trials: dict[tuple[str, Interface], list[Path]] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)

    def put(self, measure: str, pid: str, interface: Interface, v: float) -> None:
        self.values.setdefault(measure, {}).setdefault(pid, {})[interface] = v


def collect(study: Study) -> Data:
    data = Data()
    for p in study.participants:
        for itf in Interface:
            runs = []
            for n in range(1, study.trials + 1):
                d = study.trial_dir(p.id, itf, n)
                info_path = d / "trial.json"
                if not info_path.exists():
                    data.problems.append(f"{p.id} {itf.value} trial {n}: not flown")
                    continue
                info = json.loads(info_path.read_text())
                if not info.get("scored"):
                    data.problems.append(f"{p.id} {itf.value} trial {n}: not scored ({info.get('outcome')})")
                    continue
                runs.append(json.loads((d / "metrics.json").read_text()))
                data.trials.setdefault((p.id, itf), []).append(d)
            for key, _label in RACE_MEASURES:
                vals = [r[key] for r in runs if r.get(key) is not None]
                if vals:
                    data.put(key, p.id, itf, float(np.mean(vals)))
            for kind in Questionnaire:
                path = study.sheet_path(p.id, itf, kind.value)
                if not path.exists():
                    data.problems.append(f"{p.id} {itf.value}: no {kind.value} sheet")
                    continue
                try:
                    scores = score(kind, json.loads(path.read_text()))
                except (SheetError, ValueError) as e:
                    data.problems.append(f"{path}: {e}")
                    continue
                for k, v in scores.items():
                    data.put(f"{kind.value}.{k}" if kind is not Questionnaire.SUS else "sus", p.id, itf, v)
    return data


def compare(study: Study, data: Data, measure: str, group: str) -> dict[str, Any]:
    members = [p.id for p in study.participants if group == ALL or p.group == group]
    per = data.values.get(measure, {})
    pairs = [(per[m][A], per[m][B]) for m in members if A in per.get(m, {}) and B in per.get(m, {})]
    a = [x for x, _ in pairs]
    b = [y for _, y in pairs]
    out: dict[str, Any] = {"measure": measure, "group": group, "pairs": len(pairs),
                           A.value: describe(a).to_dict(), B.value: describe(b).to_dict()}
    out["wilcoxon"] = wilcoxon(a, b).to_dict() if pairs else None
    return out


def _f(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return f"{v:.{digits}f}"


def _p(v: float | None) -> str:
    return "n/a" if v is None else ("< 0.001" if v < 0.001 else f"{v:.3f}")


COLUMNS = ["group", "measure", "n", "gesture_mean", "gesture_sd", "rc_mean", "rc_sd", "V", "p", "method", "effect_r"]


def _row(label: str, c: dict[str, Any]) -> list[str]:
    w = c["wilcoxon"] or {}
    return [c["group"], label, str(c["pairs"]), _f(c[A.value]["mean"]), _f(c[A.value]["sd"]), _f(c[B.value]["mean"]),
            _f(c[B.value]["sd"]), _f(w.get("V"), 1), _p(w.get("p")), w.get("method", "n/a"), _f(w.get("effect_r"))]


def _table(title: str, rows: list[list[str]], note: str) -> str:
    head = ["Group", "Measure", "n", "Gesture mean", "Gesture SD", "RC mean", "RC SD", "V", "p", "method", "r"]
    out = [f"# {title}", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out + ["", note, ""])


def _write(path: Path, title: str, rows: list[list[str]], note: str) -> None:
    path.with_suffix(".md").write_text(_table(title, rows, note))
    with path.with_suffix(".csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        w.writerows(rows)


NOTE = ("Means and SDs over participants (each participant's value the mean of their scored trials); V: the "
        "Wilcoxon signed-rank statistic of gesture - RC (sum of positive ranks, zero differences dropped); p "
        "two-sided, exact without ties or zeros, else the normal approximation with continuity correction; r: the "
        "matched-pairs rank-biserial correlation.")


def table_measures() -> tuple[list[tuple[str, str]], list[tuple[str, str]]]:
    t2 = [(f"tlx.{d.value}", f"NASA-TLX {TLX_LABELS[d]}") for d in TlxDimension] + [("tlx.overall", "NASA-TLX overall")]
    t2 += [(f"ueq.{s.value}", f"UEQ {s.value.capitalize()}") for s in UeqScale] + [("sus", "SUS")]
    return list(RACE_MEASURES), t2


def build(study: Study, out: Path) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    data = collect(study)
    t1, t2 = table_measures()
    groups = [ALL, *study.groups]
    results: dict[str, Any] = {"table1": [], "table2": [], "problems": data.problems, "ueq_benchmark": {}}
    for name, measures, title in (("table1", t1, "Table I: race performance"),
                                  ("table2", t2, "Table II: workload, user experience and usability")):
        rows = []
        for g in groups:
            for key, label in measures:
                c = compare(study, data, key, g)
                results[name].append({**c, "label": label})
                rows.append(_row(label, c))
        _write(out / name, title, rows, NOTE)
    for itf in Interface:
        results["ueq_benchmark"][itf.value] = {}
        for s in UeqScale:
            vals = [v[itf] for v in data.values.get(f"ueq.{s.value}", {}).values() if itf in v]
            if vals:
                results["ueq_benchmark"][itf.value][s.value] = benchmark(s, float(np.mean(vals))).value
    bench_lines = ["| UEQ scale | Gesture | RC |", "|---|---|---|"]
    for s in UeqScale:
        bench_lines.append(f"| {s.value.capitalize()} | {results['ueq_benchmark'][A.value].get(s.value, 'n/a')} | "
                           f"{results['ueq_benchmark'][B.value].get(s.value, 'n/a')} |")
    with (out / "table2.md").open("a") as fh:
        fh.write("\nUEQ benchmark category of each scale's mean (Schrepp, Hinderks and Thomaschewski 2017):\n\n"
                 + "\n".join(bench_lines) + "\n")
    figures(study, data, results, out)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    return results


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


COLOURS = {A: "tab:blue", B: "tab:orange"}


def _bars(ax: Any, labels: list[str], rows: list[dict[str, Any]]) -> None:
    x = np.arange(len(labels))
    for k, itf in enumerate((A, B)):
        means = [r[itf.value]["mean"] for r in rows]
        lo = [r[itf.value]["mean"] - r[itf.value]["ci95_low"] for r in rows]
        hi = [r[itf.value]["ci95_high"] - r[itf.value]["mean"] for r in rows]
        err = np.nan_to_num(np.array([lo, hi]))
        ax.bar(x + (k - 0.5) * 0.38, np.nan_to_num(means), 0.38, yerr=err, capsize=3, color=COLOURS[itf],
               label="Gesture" if itf is A else "RC")
    ax.set_xticks(x, labels, rotation=20, ha="right")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend()


def figures(study: Study, data: Data, results: dict[str, Any], out: Path) -> None:
    plt = _pyplot()
    overall = [r for r in results["table2"] if r["group"] == ALL]
    tlx = [r for r in overall if r["measure"].startswith("tlx.")]
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    _bars(ax, [r["label"].removeprefix("NASA-TLX ") for r in tlx], tlx)
    ax.set_ylim(0, 100)  # the scale's own range; a small sample's interval may reach past it
    ax.set_ylabel("score (0-100, lower is less workload)")
    ax.set_title("NASA-TLX (unweighted), mean and 95 % CI")
    fig.tight_layout()
    fig.savefig(out / "figure_tlx.png")
    plt.close(fig)

    ueq = [r for r in overall if r["measure"].startswith("ueq.")]
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    _bars(ax, [r["label"].removeprefix("UEQ ") for r in ueq], ueq)
    for y in (UEQ_NEUTRAL, -UEQ_NEUTRAL):
        ax.axhline(y, color="0.3", ls="--", lw=1)
    ax.set_ylim(-3, 3)
    ax.set_ylabel("scale mean (-3..+3); dashed: the +-0.8 neutral band")
    ax.set_title("UEQ, mean and 95 % CI")
    fig.tight_layout()
    fig.savefig(out / "figure_ueq.png")
    plt.close(fig)

    track = load_track(study.track)
    fig, axes = plt.subplots(1, 2, figsize=(12, 6), dpi=110, sharex=True, sharey=True)
    for ax, itf in zip(axes, (A, B), strict=True):
        for (_pid, i), dirs in sorted(data.trials.items()):
            if i is not itf:
                continue
            for d in dirs:
                try:
                    traj = load_csv(d / "trajectory.csv")
                except Exception:  # a trial without its CSV still counts in the tables
                    continue
                ax.plot(traj.pos[:, 1], traj.pos[:, 0], color=COLOURS[itf], lw=0.8, alpha=0.5)
        for g in track.gates:
            c, a = g.centre, g.across * g.width / 2
            ax.plot([c[1] - a[1], c[1] + a[1]], [c[0] - a[0], c[0] + a[0]], color="k", lw=3)
        ax.set_title(f"{'Gesture' if itf is A else 'RC'}: every scored trial")
        ax.set_xlabel("east (m)")
        ax.set_aspect("equal", adjustable="box")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("north (m)")
    fig.suptitle(f"Trajectories over the {track.name} track")
    fig.tight_layout()
    fig.savefig(out / "figure_trajectories.png")
    plt.close(fig)
