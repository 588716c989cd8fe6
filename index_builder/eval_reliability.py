"""Reliability of ``vloc eval``'s answers, per stage: is each stage's confidence the share of
its answers that are right, and does its ``accuracy_m`` hold as often as it says?

Per stage that produced answers (classify from the D&C classifier on every query; retrieve,
rerank and refine from the cascade's answers that stage made), on the queries' own coordinates:

* the reliability diagram (answers binned by confidence: mean confidence against the fraction
  right, right meaning within the evaluation's threshold, 25 m),
* the expected calibration error and the gap |mean confidence - fraction right|,
* the coverage of ``accuracy_m``: the share of answers whose error is within the radius they
  stated, beside the share they promised (their mean confidence, the contract of
  ``LocalizeOut.accuracy_m``), with a 95 % Wilson interval on the observed share, since the
  fixtures have 5 to 1800 queries.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from services.common.calibration import radius_coverage, reliability
from services.common.geo import format_metres
from services.contracts.stages import Stage

BINS = 10
Z95 = 1.96


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float] | None:
    """The Wilson score interval of a binomial share (honest at n = 5, unlike the normal one)."""
    if n == 0:
        return None
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def stage_reliability(confidence, error_m, accuracy_m, threshold_m: float) -> dict:
    """One stage's report from its answers' confidences, errors (metres; inf: no location) and
    stated radii."""
    confidence = np.asarray(confidence, dtype=np.float64)
    errors = np.asarray(error_m, dtype=np.float64)
    right = errors <= threshold_m
    out = reliability(confidence, right, BINS)
    coverage = radius_coverage(errors, accuracy_m)
    coverage["promised"] = out["mean_confidence"]
    coverage["interval"] = wilson_interval(coverage["held"], coverage["n"])
    # the promise holds when what was observed is not below what was promised, up to the
    # sampling error of the observed share
    coverage["holds"] = bool(coverage["n"] and coverage["interval"][1] >= coverage["promised"] - 1e-9)
    out["accuracy"] = coverage
    out["right_interval"] = wilson_interval(int(right.sum()), len(right))
    return out


def answers_by_stage(answers: list[dict]) -> dict[str, dict]:
    """The cascade's scored answers (``index_builder.evaluate.score_answer``), grouped by the
    stage that produced them, as arrays for :func:`stage_reliability`."""
    grouped: dict[str, dict[str, list]] = {}
    for a in answers:
        if a["stage"] is None or a["confidence"] is None:
            continue
        g = grouped.setdefault(a["stage"], {"confidence": [], "error_m": [], "accuracy_m": []})
        g["confidence"].append(a["confidence"])
        g["error_m"].append(a["error_m"])
        g["accuracy_m"].append(a["accuracy_m"])
    return grouped


def reliability_report(runs: dict[Stage, list[dict]], threshold_m: float) -> dict:
    """Per stage: ``runs`` maps the stage a cascade run went until to its scored answers; the
    stage is judged on the answers it produced itself in that run (an answer that fell back to
    an earlier stage, a re-ranking that verified nothing, is that stage's, judged in its run)."""
    stages: dict[str, dict] = {}
    for until in sorted(runs, key=list(Stage).index):
        g = answers_by_stage(runs[until]).get(str(until))
        if g:
            stages[str(until)] = stage_reliability(g["confidence"], g["error_m"], g["accuracy_m"], threshold_m)
    return {"threshold_m": threshold_m, "bins": BINS, "stages": stages}


def format_reliability(report: dict) -> str:
    """The printed table: one row per stage."""
    rows = [("stage", "n", "mean conf", "right (95% CI)", "gap", "ECE", "radius held (95% CI) / promised", "median r")]
    for stage, r in report["stages"].items():
        a = r["accuracy"]
        lo, hi = r["right_interval"] or (float("nan"), float("nan"))
        alo, ahi = a["interval"] or (float("nan"), float("nan"))
        rows.append(
            (
                stage,
                str(r["n"]),
                f"{r['mean_confidence']:.2f}",
                f"{r['fraction_right']:.2f} ({lo:.2f}-{hi:.2f})",
                f"{r['gap']:.2f}",
                f"{r['ece']:.2f}",
                f"{a['held']}/{a['n']} = {a['coverage']:.2f} ({alo:.2f}-{ahi:.2f}) / {a['promised']:.2f}"
                + ("" if a["holds"] else " NOT HELD"),
                format_metres(a["median_radius_m"]),
            )
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["| " + " | ".join(c.ljust(w) for c, w in zip(row, widths)) + " |" for row in rows]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    return f"reliability (right = within {report['threshold_m']:g} m):\n" + "\n".join(lines)


def plot_reliability(report: dict, path: Path, title: str) -> None:
    """One reliability diagram per stage: fraction right against mean confidence per bin (dot
    size by count), the diagonal, and the stage's ECE and radius coverage in its title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stages = report["stages"]
    fig, axes = plt.subplots(1, max(1, len(stages)), figsize=(3.2 * max(1, len(stages)), 3.4), squeeze=False)
    for ax, (stage, r) in zip(axes[0], stages.items()):
        ax.plot([0, 1], [0, 1], color="grey", lw=1, ls="--")
        bins = r["bins"]
        if bins:
            ax.bar(
                [(b["lo"] + b["hi"]) / 2 for b in bins],
                [b["right"] for b in bins],
                width=1.0 / report["bins"],
                alpha=0.25,
                color="tab:blue",
                edgecolor="tab:blue",
            )
            ax.scatter(
                [b["confidence"] for b in bins],
                [b["right"] for b in bins],
                s=[12 + 4 * b["n"] ** 0.75 for b in bins],
                color="tab:blue",
            )
            for b in bins:
                ax.annotate(
                    str(b["n"]), (b["confidence"], b["right"]), fontsize=6, xytext=(3, 3), textcoords="offset points"
                )
        a = r["accuracy"]
        ax.set_title(
            f"{stage}: n={r['n']}, ECE {r['ece']:.2f}\nconf {r['mean_confidence']:.2f} vs right "
            f"{r['fraction_right']:.2f}; radius held {a['coverage']:.2f}",
            fontsize=8,
        )
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("confidence")
        ax.set_ylabel("fraction right")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
