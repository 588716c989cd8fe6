"""Pictures for ``vloc eval``: the recall curves (the server's answers solid, stage diagnostics
dashed), and a few queries beside the answer's top candidates, framed green (within the
threshold) or red (wrong)."""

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


def plot_eval(report: dict, queries, artifact, path: Path, threshold_m: float, examples: int = 4, top: int = 3) -> None:
    """``report``: :func:`index_builder.evaluate.evaluate`'s; the examples are its per-query
    answers (``report["per_query"]``), what the server answered; ``queries``: their dataset."""
    answers = report["per_query"]
    n_examples = min(examples, len(answers))
    fig = plt.figure(figsize=(3 + 2.2 * (top + 1), 3 + 2.0 * n_examples))
    grid = fig.add_gridspec(n_examples + 1, top + 1, height_ratios=[1.4] + [1] * n_examples)

    ax = fig.add_subplot(grid[0, :])
    curves = [("answer until retrieve", report["retrieval"], "-")]
    curves += [(f"answer until rerank: {name}", values, "-") for name, values in report.get("extra_tables", {}).items()]
    curves += [(f"{name} (diagnostic)", values, "--") for name, values in report.get("diagnostics", {}).items()]
    for label, values, style in curves:
        ns = [int(k.split("@")[1]) for k in values]
        ax.plot(ns, list(values.values()), style, marker="o", label=label)
    ax.set_xscale("log")
    ax.set_xticks(ns)
    ax.set_xticklabels([str(n) for n in ns])
    ax.set_ylim(0, 100)
    ax.set_xlabel("N")
    ax.set_ylabel(f"recall@N (%), {threshold_m:g} m")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(
        f"{artifact.name}/{artifact.version}: {report['queries']} queries, {report['map']['images']} database images"
    )

    # show the wrong ones first: they are what a person wants to look at
    order = np.argsort([a["hit@1"] for a in answers], kind="stable")[:n_examples]
    image_root = Path(artifact.manifest.source.get("path", ""))
    for row, q in enumerate(order, start=1):
        answer = answers[q]
        _show(
            fig.add_subplot(grid[row, 0]),
            read_image_file(queries.root / answer["query"]),
            f"query ({answer['stage'] or 'no answer'}, {answer['status']})\n" + Path(answer["query"]).name[-28:],
        )
        for col, (image_path, score, dist) in enumerate(zip(answer["paths"], answer["scores"], answer["distances_m"])):
            if col >= top:
                break
            rgb = read_image_file(image_root / image_path) if (image_root / image_path).is_file() else None
            ax = fig.add_subplot(grid[row, col + 1])
            title = f"#{col + 1} sim {score:.2f}, {dist:.0f} m"
            if rgb is None:
                ax.text(0.5, 0.5, "image not on disk", ha="center", va="center")
                rgb = np.zeros((2, 2, 3), np.uint8)
            _show(ax, rgb, title, "green" if dist <= threshold_m else "red")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
