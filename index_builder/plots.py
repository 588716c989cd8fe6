"""Pictures for ``vloc eval``: the recall curve, and a few queries beside their top
predictions, framed green (within the threshold) or red (wrong)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: never needs a display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from services.common.images import read_image_file  # noqa: E402


def _show(ax, rgb, title, colour=None):
    ax.imshow(rgb)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=7)
    if colour:
        for spine in ax.spines.values():
            spine.set_edgecolor(colour)
            spine.set_linewidth(4)


def plot_eval(report: dict, run, artifact, path: Path, threshold_m: float, examples: int = 4, top: int = 3) -> None:
    n_examples = min(examples, len(run.queries.records))
    fig = plt.figure(figsize=(3 + 2.2 * (top + 1), 3 + 2.0 * n_examples))
    grid = fig.add_gridspec(n_examples + 1, top + 1, height_ratios=[1.4] + [1] * n_examples)

    ax = fig.add_subplot(grid[0, :])
    curves = {"retrieval": report["retrieval"], **report.get("extra_tables", {})}
    for label, values in curves.items():
        ns = [int(k.split("@")[1]) for k in values]
        ax.plot(ns, list(values.values()), marker="o", label=label)
    ax.set_xscale("log")
    ax.set_xticks(ns)
    ax.set_xticklabels([str(n) for n in ns])
    ax.set_ylim(0, 100)
    ax.set_xlabel("N")
    ax.set_ylabel(f"recall@N (%), {threshold_m:g} m")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"{artifact.name}/{artifact.version}: {report['queries']} queries, {report['map']['images']} database images")

    # show the wrong ones first: they are what a person wants to look at
    order = np.argsort(run.distances[:, 0] <= threshold_m, kind="stable")[:n_examples]
    for row, q in enumerate(order, start=1):
        query = run.queries.records[q]
        _show(fig.add_subplot(grid[row, 0]), read_image_file(run.queries.root / query.path), "query\n" + Path(query.path).name[-28:])
        for col in range(top):
            db = int(run.ids[q, col])
            if db < 0:
                continue
            dist = run.distances[q, col]
            rgb = read_image_file(Path(artifact.manifest.source.get("path", "")) / artifact.images.path[db]) \
                if (Path(artifact.manifest.source.get("path", "")) / artifact.images.path[db]).is_file() else None
            ax = fig.add_subplot(grid[row, col + 1])
            title = f"#{col + 1} sim {run.similarities[q, col]:.2f}, {dist:.0f} m"
            if rgb is None:
                ax.text(0.5, 0.5, "image not on disk", ha="center", va="center")
                rgb = np.zeros((2, 2, 3), np.uint8)
            _show(ax, rgb, title, "green" if dist <= threshold_m else "red")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
