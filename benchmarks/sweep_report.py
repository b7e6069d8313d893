"""The sweep's reports: the markdown table, the CSV (one row per setting), the dose-response PNG, and the analogue of
the TAE paper's Table II (the risky rate's relative change against offset 0, ego-vs-any and over all pairs)."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

import numpy as np

from agents.evaluation import RATE_KEYS
from benchmarks.sweep_statistics import CHANGE_KEYS, PET_QUANTILES, TTC_QUANTILES, _bootstrap, _relative
from generators.atomic_io import atomic_path

#: Table II of the TAE paper: relative change of the risky-scenario count (closest distance between two vehicles
#: < 0.5 m, replayed ego) against the most-likely generation, by aggressiveness offset (sigma).
PAPER_TABLE_II = {-3.0: -0.100, -2.0: -0.108, -1.0: -0.060, 0.5: 0.084, 1.0: 0.659, 1.5: 2.275}
#: The paper's change under the intention switch toward lane changes (Section IV).
PAPER_INTENTION_SWITCH = 0.355


def _fmt(v: float, spec: str, unit: str = "") -> str:
    if math.isinf(v):
        return ("+" if "+" in spec else "") + "inf" if v > 0 else "-inf"
    return format(v, spec) + unit


def _interval(v: float | None, ci: list | None, spec: str, scale: float = 1.0, unit: str = "") -> str:
    """``v [lo, hi]`` (``n/a`` for None; the interval left off when it is undefined)."""
    if v is None or math.isnan(v):
        return "n/a"
    text = _fmt(v * scale, spec, unit)
    if ci is None or any(c is None or math.isnan(c) for c in ci):
        return text
    lo, hi = (_fmt(c * scale, spec) for c in ci)
    return f"{text} [{lo}, {hi}]"


def _pet_cell(r: dict) -> str:
    """``q10 / q50 (n)`` of the setting's pooled post-encroachment times (``n/a`` without cut-ins)."""
    if r.get("pet_samples") is None:
        return "n/a"
    if not r["pet_samples"]:
        return "n/a (0)"
    q = " / ".join(_fmt(r[f"pet_q{round(x * 100):02d}_s"], ".2f") for x in PET_QUANTILES)
    return f"{q} ({r['pet_samples']})"


def markdown_table(rows: list[dict]) -> str:
    """The per-setting table (rates with Wilson 95% intervals, the rest with paired-bootstrap 95% intervals)."""
    head = [
        "setting", "episodes", "collision", "at fault", "risky", "min TTC q10 (s)", "min TTC q50 (s)",
        "risky p - p0", "risky (p - p0) / p0", "collision p - p0", "collision (p - p0) / p0", "conflict",
        "conflict p - p0", "min headway q50 (s)", "max DRAC q50 (m/s^2)", "hard braking",
        "PET " + " / ".join(f"q{round(q * 100):02d}" for q in PET_QUANTILES) + " (s) (cut-ins)",
        "mean headway (s)", "background collisions",
    ]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [
            r["setting"],
            str(r["episodes"]),
            *(_interval(r[f"{k}_rate"], r[f"{k}_rate_ci95"], ".1f", 100, "%") for k in RATE_KEYS),
            *(_interval(r[f"min_ttc_q{round(q * 100):02d}_s"], r[f"min_ttc_q{round(q * 100):02d}_s_ci95"], ".1f")
              for q in TTC_QUANTILES),
        ]  # fmt: skip
        for k in CHANGE_KEYS:
            if r["reference"]:
                cells += ["reference", "reference"]
                continue
            cells.append(_interval(r[f"{k}_abs_change"], r[f"{k}_abs_change_ci95"], "+.1f", 100, " pp"))
            cells.append(_interval(r[f"{k}_rel_change"], r[f"{k}_rel_change_ci95"], "+.0f", 100, "%"))
        cells.append(_interval(r.get("conflict_rate"), r.get("conflict_rate_ci95"), ".1f", 100, "%"))
        if r["reference"]:
            cells.append("reference")
        else:
            cells.append(_interval(r.get("conflict_abs_change"), r.get("conflict_abs_change_ci95"), "+.1f", 100, " pp"))
        cells.append(_interval(r.get("min_time_headway_q50_s"), r.get("min_time_headway_q50_s_ci95"), ".2f"))
        cells.append(_interval(r.get("max_drac_q50_mps2"), r.get("max_drac_q50_mps2_ci95"), ".2f"))
        cells.append(_interval(r.get("hard_braking_rate"), r.get("hard_braking_rate_ci95"), ".1f", 100, "%"))
        cells.append(_pet_cell(r))
        cells.append(_interval(r["mean_time_headway_s"], None, ".2f"))
        cells.append(_interval(r["background_collision_episode_rate"], None, ".0f", 100, "%"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


CSV_FIELDS = (
    "setting",
    "offset",
    "intention",
    "affected",
    "episodes",
    *(f"{k}_{x}" for k in RATE_KEYS for x in ("rate", "rate_lo", "rate_hi")),
    *(f"min_ttc_q{round(q * 100):02d}_s{x}" for q in TTC_QUANTILES for x in ("", "_lo", "_hi")),
    *(f"{k}_{c}{x}" for k in CHANGE_KEYS for c in ("abs_change", "rel_change") for x in ("", "_lo", "_hi")),
    *(f"{k}_{x}" for k in ("conflict", "hard_braking") for x in ("rate", "rate_lo", "rate_hi")),
    *(f"conflict_abs_change{x}" for x in ("", "_lo", "_hi")),
    *(f"{k}{x}" for k in ("min_time_headway_q50_s", "max_drac_q50_mps2") for x in ("", "_lo", "_hi")),
    "hard_braking_events_mean",
    "cut_ins_mean",
    "pet_samples",
    *(f"pet_q{round(q * 100):02d}_s" for q in PET_QUANTILES),
    "ego_mean_speed_mps_mean",
    "mean_time_headway_s",
    "mean_aggressiveness",
    "forced_lane_changes_mean",
    "background_collision_episode_rate",
)


def _csv_value(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    return str(v)


def csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_FIELDS)
    for r in rows:
        flat = dict(r)
        for key, ci in r.items():
            if key.endswith("_ci95"):
                stem = key[: -len("_ci95")]
                flat[stem + "_lo"], flat[stem + "_hi"] = ci if ci is not None else (None, None)
        w.writerow([_csv_value(flat.get(k)) for k in CSV_FIELDS])
    return buf.getvalue()


def plot(rows: list[dict], path: Path, title: str) -> None:
    """Dose-response PNG: risky, collision and conflict rate (Wilson 95% bands; conflicts per
    :mod:`tae_env.surrogate_safety`) against the offset; the switch as markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import PercentFormatter

    sweep = [r for r in rows if r["intention"] is None]
    switch = [r for r in rows if r["intention"] is not None]
    x = np.asarray([r["offset"] for r in sweep])
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    kinds = [("risky", "tab:orange", "risky (< 0.5 m)"), ("collision", "tab:red", "collision")]
    if all("conflict_rate" in r for r in rows):
        kinds.append(("conflict", "tab:blue", "conflict (TTC < 1.5 s, DRAC > 3.4, headway < 0.5 s)"))
    shift = {"risky": 0.08, "collision": -0.08, "conflict": 0.0}
    for k, colour, label in kinds:
        y = np.asarray([r[f"{k}_rate"] for r in sweep])
        lo = np.asarray([r[f"{k}_rate_ci95"][0] for r in sweep])
        hi = np.asarray([r[f"{k}_rate_ci95"][1] for r in sweep])
        ax.plot(x, y, "o-", color=colour, label=label)
        ax.fill_between(x, lo, hi, color=colour, alpha=0.2, linewidth=0)
        for j, r in enumerate(switch):
            lo_s, hi_s = r[f"{k}_rate_ci95"]
            ax.errorbar(
                [r["offset"] + shift[k]],
                [r[f"{k}_rate"]],
                yerr=[[r[f"{k}_rate"] - lo_s], [hi_s - r[f"{k}_rate"]]],
                fmt="*",
                markersize=11,
                color=colour,
                capsize=3,
                label=f"{label}, {r['setting']} ({r['intention']}, {r['affected']})" if j == 0 else None,
            )
    ax.set_xlabel("aggressiveness offset (prior sigma, + = shorter headways)")
    ax.set_ylabel("episode rate (95% Wilson band)")
    ax.set_ylim(bottom=0)
    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def _paper_change(row: dict) -> float | None:
    """The paper's relative change for a sweep row (None where the paper has no such setting)."""
    if row["intention"] is not None:
        return PAPER_INTENTION_SWITCH if row["offset"] == 0 else None
    return PAPER_TABLE_II.get(row["offset"])


def table_ii_rows(rows: list[dict], records: dict[str, list[dict]]) -> list[dict]:
    """The Table II analogue per setting (``rows`` from :func:`benchmarks.sweep_statistics.summarize`, ``records``
    the episode records by setting, sorted by seed).

    Each row: ``setting``, ``offset``, ``intention``, ``paper_rel_change``; the ego-vs-any risky rate, its relative
    change (p - p0) / p0 and paired-bootstrap 95 % interval (the sweep row's ``risky_*``); the same for the risky
    rate over all pairs of vehicles (``risky_any_pair_*``, None for records without it); ``p0`` values None make the
    relative changes None.
    """
    ref = next(i for i, r in enumerate(rows) if r["reference"])
    ref_name = rows[ref]["setting"]
    have_pairs = all("risky_any_pair" in r for recs in records.values() for r in recs)
    base = np.asarray([bool(r["risky_any_pair"]) for r in records[ref_name]], float) if have_pairs else None
    out = []
    for i, r in enumerate(rows):
        row = {
            "setting": r["setting"],
            "offset": r["offset"],
            "intention": r["intention"],
            "reference": r["reference"],
            "episodes": r["episodes"],
            "paper_rel_change": _paper_change(r),
            "risky_rate": r["risky_rate"],
            "risky_rate_ci95": r["risky_rate_ci95"],
            "risky_rel_change": r["risky_rel_change"],
            "risky_rel_change_ci95": r["risky_rel_change_ci95"],
            "collision_rate": r["collision_rate"],
            "background_collision_episode_rate": r["background_collision_episode_rate"],
        }
        keys = ("risky_any_pair_episodes", "risky_any_pair_rate", "risky_any_pair_rel_change")
        row.update(dict.fromkeys((*keys, "risky_any_pair_rel_change_ci95", "min_pair_distance_q50_m")))
        if base is not None:
            a = np.asarray([bool(e["risky_any_pair"]) for e in records[r["setting"]]], float)
            p, p0 = float(a.mean()), float(base.mean())
            row["risky_any_pair_episodes"], row["risky_any_pair_rate"] = int(a.sum()), p
            if p0 > 0:
                row["risky_any_pair_rel_change"] = (p - p0) / p0
                ci = [0.0, 0.0] if r["reference"] else _bootstrap((a, base), _relative, (i, 60))
                row["risky_any_pair_rel_change_ci95"] = ci
            dist = [float(e["min_pair_distance"]) for e in records[r["setting"]]]
            row["min_pair_distance_q50_m"] = float(np.median(dist))
        out.append(row)
    return out


def table_ii_markdown(rows: list[dict]) -> str:
    """The Table II analogue as markdown: per setting, the paper's relative change beside this sweep's (ego-vs-any
    and all pairs, with paired-bootstrap 95 % intervals; ``n/a`` when p0 = 0)."""
    head = [
        "setting", "paper (p - p0) / p0", "risky ego-vs-any", "ego-vs-any (p - p0) / p0", "risky all pairs",
        "all pairs (p - p0) / p0", "min pair distance q50 (m)", "collision", "background collisions",
    ]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        paper = "n/a" if r["paper_rel_change"] is None else f"{r['paper_rel_change'] * 100:+.1f}%"
        if r["reference"]:
            paper = ego = pairs = "reference"
        else:
            ego = _interval(r["risky_rel_change"], r["risky_rel_change_ci95"], "+.0f", 100, "%")
            pairs = _interval(r["risky_any_pair_rel_change"], r["risky_any_pair_rel_change_ci95"], "+.0f", 100, "%")
        n = r["episodes"]
        pair_rate = r["risky_any_pair_rate"]
        cells = [
            r["setting"],
            paper,
            f"{r['risky_rate']:.1%} ({round(r['risky_rate'] * n)}/{n})",
            ego,
            "n/a" if pair_rate is None else f"{pair_rate:.1%} ({r['risky_any_pair_episodes']}/{n})",
            pairs,
            _interval(r["min_pair_distance_q50_m"], None, ".2f"),
            f"{r['collision_rate']:.1%}",
            _interval(r["background_collision_episode_rate"], None, ".0f", 100, "%"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
