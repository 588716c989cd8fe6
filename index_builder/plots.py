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


def plot_pnp_inliers(
    path: Path,
    query: np.ndarray,
    database: np.ndarray | None,
    observed: np.ndarray,
    reprojected: np.ndarray,
    database_xy: np.ndarray,
    query_title: str,
    database_title: str,
    lines: int = 40,
) -> None:
    """A posed query beside its matched database image: the PnP inliers' keypoints in the query
    (green) and the 3D points reprojected by the pose (red crosses, joined to their keypoint),
    the database keypoints that observe the same points (green), and ``lines`` of the pairs
    joined across. ``database_xy`` are in the order of the first ``len(database_xy)`` inliers."""
    from matplotlib.patches import ConnectionPatch

    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 5.5))
    _show(left, query, query_title)
    left.scatter(observed[:, 0], observed[:, 1], s=10, facecolors="none", edgecolors="lime", linewidths=0.8)
    left.scatter(reprojected[:, 0], reprojected[:, 1], s=12, marker="+", color="red", linewidths=0.8)
    for (x0, y0), (x1, y1) in zip(observed, reprojected):
        left.plot([x0, x1], [y0, y1], color="red", linewidth=0.6)
    if database is None:
        right.text(0.5, 0.5, "image not on disk", ha="center", va="center")
        database = np.zeros((2, 2, 3), np.uint8)
    _show(right, database, database_title)
    if len(database_xy):
        right.scatter(database_xy[:, 0], database_xy[:, 1], s=10, facecolors="none", edgecolors="lime", linewidths=0.8)
        for k in np.linspace(0, len(database_xy) - 1, min(lines, len(database_xy))).round().astype(int):
            fig.add_artist(
                ConnectionPatch(
                    observed[k], database_xy[k], "data", "data", axesA=left, axesB=right, color="yellow", linewidth=0.5
                )
            )
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)
