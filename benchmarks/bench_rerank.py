"""Re-ranking cost and discrimination on the shared real images.

1. Per-query re-rank time for K candidates, database features read from the memory-mapped store
   versus extracted from the database images at query time, the query extracted once in both
   (the fair baseline: the published protocol's re-extraction of the query for every pair is
   not what anyone would deploy), split into query extraction, database extraction or feature
   loading, matching and verification, with the store's bytes per database image. Costs are
   measured per candidate on one candidate pool (the first K of it for every K), for several
   queries: matching and verification are the same computation in both protocols (cached
   features equal fresh ones bit for bit) and are timed once per pair; a candidate's extraction
   does not depend on the query and is timed once per candidate.
2. Fundamental matrix (USAC MAGSAC, 2 px) versus homography (USAC MAGSAC, 24 px as the published
   scorer and 2 px) at separating matching from non-matching pairs: the landmark queries against
   every landmark database photo, plus the two image pairs.

Database: landmarks + corridor + pairs images (repeated under new ids when K exceeds them).
Decoding is done once up front and excluded from both protocols.

    .venv/bin/python benchmarks/bench_rerank.py --json rerank_bench.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from index_builder.eval_reliability import wilson_interval  # noqa: E402
from services.common.images import read_image_file  # noqa: E402
from services.rerank import FeatureCacheReader, FeatureCacheWriter, Reranker, get_preset  # noqa: E402

SEPARATION_MODELS = {
    "F 2px (default)": {"geometric_model": "fundamental", "ransac_threshold_px": 2.0},
    "H 24px (published)": {"geometric_model": "homography", "ransac_threshold_px": 24.0},
    "H 2px": {"geometric_model": "homography", "ransac_threshold_px": 2.0},
}


def landmark_of(path: Path) -> str:
    """The landmark name in a landmarks/ file name (the VPR note field, less the photo ids)."""
    note = path.name.split("@")[14]
    return "_".join(part for part in note.split("_") if not part.isdigit())


def load_database(data: Path) -> list[tuple[str, np.ndarray]]:
    paths = sorted((data / "landmarks" / "database").glob("*.jpg"))
    paths += sorted((data / "pairs").glob("*.[jJ][pP][gG]"))
    paths += sorted((data / "corridor" / "database").glob("*.jpg"))
    return [(path.name, read_image_file(path)) for path in paths]


def build_store(reranker: Reranker, database, directory: Path) -> tuple[FeatureCacheReader, float]:
    started = time.perf_counter()
    with FeatureCacheWriter(directory, reranker.config, reranker.extract.descriptor_dim) as writer:
        for image_id, rgb in database:
            writer.add(image_id, reranker.extract(rgb))
    return FeatureCacheReader(directory), (time.perf_counter() - started) / len(database)


def candidates_for(database, k: int) -> list[tuple[str, np.ndarray]]:
    """K candidates, the database repeated under suffixed ids when it is smaller than K."""
    return [
        (f"{database[i % len(database)][0]}#{i // len(database)}", database[i % len(database)][1]) for i in range(k)
    ]


def per_candidate_costs(reranker: Reranker, cached: Reranker, reader, query_rgb, pool, extraction_ms) -> dict:
    """One query against the pool: its extraction, and per candidate the loading, matching and
    verification times (ms); ``extraction_ms`` holds each candidate's extraction time."""
    started = time.perf_counter()
    query = reranker.extract(query_rgb)
    costs = {
        "query_extraction": (time.perf_counter() - started) * 1e3,
        "loading": [],
        "matching": [],
        "verification": [],
    }
    for image_id, _ in pool:
        started = time.perf_counter()
        database = reader.get(image_id)
        costs["loading"].append((time.perf_counter() - started) * 1e3)
        _, matching_ms, verification_ms = cached.verify_pair(query, database)
        costs["matching"].append(matching_ms)
        costs["verification"].append(verification_ms)
    costs["database_extraction"] = list(extraction_ms)
    return costs


def totals_for_k(costs: dict, k: int) -> dict:
    """Both protocols' per-query totals for the first ``k`` candidates of the pool."""
    shared = {part: sum(costs[part][:k]) for part in ("matching", "verification")}
    cached = {"query_extraction": costs["query_extraction"], "loading": sum(costs["loading"][:k]), **shared}
    fresh = {
        "query_extraction": costs["query_extraction"],
        "database_extraction": sum(costs["database_extraction"][:k]),
        **shared,
    }
    cached["total"], fresh["total"] = sum(cached.values()), sum(fresh.values())
    return {"cached_ms": cached, "re_extracting_ms": fresh, "speedup": fresh["total"] / cached["total"]}


def mean_ci(values: list[float]) -> dict:
    """Mean and a 95% t interval over queries (normal quantile beyond 30 queries)."""
    t95 = {1: 12.71, 2: 4.30, 3: 3.18, 4: 2.78, 5: 2.57, 6: 2.45, 7: 2.36, 8: 2.31, 9: 2.26, 10: 2.23}
    mean = statistics.fmean(values)
    if len(values) < 2:
        return {"mean": mean, "ci95": None, "n": len(values)}
    half = t95.get(len(values) - 1, 1.96 if len(values) > 30 else 2.1) * statistics.stdev(values) / len(values) ** 0.5
    return {"mean": mean, "ci95": [mean - half, mean + half], "n": len(values)}


def separation(preset: str, data: Path) -> dict:
    """Inliers of matching and non-matching pairs under each geometric model."""
    queries = sorted((data / "landmarks" / "queries").glob("*.jpg"))
    database = sorted((data / "landmarks" / "database").glob("*.jpg"))
    base = Reranker(preset)
    features = {path: base.extract(read_image_file(path)) for path in queries + database}
    pairs = [(q, d, landmark_of(q) == landmark_of(d)) for q in queries for d in database]
    pair_dir = data / "pairs"
    for first, second, same in [
        ("DSC_0410.JPG", "DSC_0411.JPG", True),
        ("sacre_coeur1.jpg", "sacre_coeur2.jpg", True),
        ("sacre_coeur1.jpg", "DSC_0410.JPG", False),
        ("sacre_coeur2.jpg", "DSC_0411.JPG", False),
    ]:
        for name in (first, second):
            features.setdefault(pair_dir / name, base.extract(read_image_file(pair_dir / name)))
        pairs.append((pair_dir / first, pair_dir / second, same))
    out = {}
    for label, change in SEPARATION_MODELS.items():
        reranker = Reranker(get_preset(preset, **change))
        scored = [(reranker.verify_pair(features[q], features[d])[0].inliers, same) for q, d, same in pairs]
        positives = np.array([s for s, same in scored if same], dtype=float)
        negatives = np.array([s for s, same in scored if not same], dtype=float)
        # AUC: chance that a matching pair outscores a non-matching one (ties count half)
        auc = float(((positives[:, None] > negatives[None]) + 0.5 * (positives[:, None] == negatives[None])).mean())
        threshold = reranker.config.min_inliers
        true_positives, false_positives = int((positives >= threshold).sum()), int((negatives >= threshold).sum())
        out[label] = {
            "matching_pairs": len(positives),
            "non_matching_pairs": len(negatives),
            "matching_median": float(np.median(positives)),
            "matching_min": float(positives.min()),
            "non_matching_median": float(np.median(negatives)),
            "non_matching_max": float(negatives.max()),
            "auc": auc,
            "min_inliers": threshold,
            "recall_at_threshold": float((positives >= threshold).mean()),
            "recall_hits": true_positives,
            "recall_ci95": wilson_interval(true_positives, len(positives)),
            "false_positive_rate_at_threshold": float((negatives >= threshold).mean()),
            "false_positives": false_positives,
            "false_positive_ci95": wilson_interval(false_positives, len(negatives)),
        }
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--data", type=Path, default=REPO_ROOT.parent / "shared" / "data", help="the shared/data folder"
    )
    parser.add_argument("--presets", nargs="+", default=["sift", "xfeat-mnn", "xfeat-lighterglue"])
    parser.add_argument("--ks", nargs="+", type=int, default=[10, 25, 100], help="candidates per query")
    parser.add_argument("--queries", type=int, default=5, help="landmark queries timed (mean and 95%% CI)")
    parser.add_argument("--json", type=Path, default=Path("rerank_bench.json"), help="where to write the figures")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    database = load_database(args.data)
    query_paths = sorted((args.data / "landmarks" / "queries").glob("*.jpg"))[: args.queries]
    queries = [read_image_file(path) for path in query_paths]
    report = {
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "torch_threads": args.threads,
            "python": platform.python_version(),
        },
        "database_images": len(database),
        "queries": [p.name for p in query_paths],
        "timing": {},
        "separation": {},
    }
    rows = []
    for preset in args.presets:
        reranker = Reranker(preset)
        reranker.extract(queries[0])  # first call loads weights and warms up allocators
        with tempfile.TemporaryDirectory() as directory:
            pool = candidates_for(database, max(args.ks))
            # the store holds each distinct image once per id, like a map's store
            store_input = list({image_id: rgb for image_id, rgb in pool}.items())
            reader, build_s_per_image = build_store(reranker, store_input, Path(directory) / "store")
            cached_reranker = Reranker(preset, reader)
            extraction_ms = []
            for _, rgb in pool:
                started = time.perf_counter()
                reranker.extract(rgb)
                extraction_ms.append((time.perf_counter() - started) * 1e3)
            per_query = [
                per_candidate_costs(reranker, cached_reranker, reader, q, pool, extraction_ms) for q in queries
            ]
            entry = {
                "bytes_per_image": reader.bytes_per_image,
                "build_seconds_per_image": build_s_per_image,
                "keypoints_per_image": reader.header["num_keypoints"] / len(reader),
                "pool": len(pool),
                "per_candidate_ms": per_query,
                "by_k": {},
            }
            for k in args.ks:
                by_query = [totals_for_k(costs, k) for costs in per_query]
                cached = {part: mean_ci([q["cached_ms"][part] for q in by_query]) for part in by_query[0]["cached_ms"]}
                fresh = {
                    part: mean_ci([q["re_extracting_ms"][part] for q in by_query])
                    for part in by_query[0]["re_extracting_ms"]
                }
                ratios = [q["speedup"] for q in by_query]
                entry["by_k"][k] = {
                    "cached_ms": cached,
                    "re_extracting_ms": fresh,
                    "speedup_of_means": fresh["total"]["mean"] / cached["total"]["mean"],
                    "speedup_per_query": ratios,
                }
                rows.append((preset, k, cached, fresh, ratios, reader.bytes_per_image))
                print(
                    f"{preset} K={k}: cached {cached['total']['mean']:.0f} ms, re-extracting "
                    f"{fresh['total']['mean']:.0f} ms, x{entry['by_k'][k]['speedup_of_means']:.2f}",
                    file=sys.stderr,
                    flush=True,
                )
        report["timing"][preset] = entry
        report["separation"][preset] = separation(preset, args.data)
        args.json.write_text(json.dumps(report, indent=2))  # after each preset: a long run keeps what it measured

    def ci(stat: dict) -> str:
        return f"{stat['mean']:.0f}" + (
            "" if stat["ci95"] is None else f" [{stat['ci95'][0]:.0f}, {stat['ci95'][1]:.0f}]"
        )

    print(
        f"| preset | K | cached total ms, mean [95% CI] over {len(queries)} queries | query extr. | loading | matching "
        "| verification | re-extracting total ms | db extr. | speedup (of means; per query min-max) | store KB/image |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for preset, k, cached, fresh, ratios, bytes_per_image in rows:
        print(
            f"| {preset} | {k} | {ci(cached['total'])} | {cached['query_extraction']['mean']:.0f} | "
            f"{cached['loading']['mean']:.1f} | {cached['matching']['mean']:.0f} | "
            f"{cached['verification']['mean']:.0f} | {ci(fresh['total'])} | {fresh['database_extraction']['mean']:.0f} | "
            f"{fresh['total']['mean'] / cached['total']['mean']:.2f}x ({min(ratios):.2f}-{max(ratios):.2f}) | "
            f"{bytes_per_image / 1024:.1f} |"
        )
    print()
    print(
        "| preset | model | matching pairs: median / min inliers | non-matching: median / max | AUC | "
        "recall / false positives at min_inliers [95% Wilson CI] |"
    )
    print("|---|---|---|---|---|---|")
    for preset, models in report["separation"].items():
        for label, s in models.items():
            print(
                f"| {preset} | {label} | {s['matching_median']:.0f} / {s['matching_min']:.0f} (n={s['matching_pairs']}) | "
                f"{s['non_matching_median']:.0f} / {s['non_matching_max']:.0f} (n={s['non_matching_pairs']}) | "
                f"{s['auc']:.3f} | {s['recall_hits']}/{s['matching_pairs']} "
                f"[{s['recall_ci95'][0]:.2f}, {s['recall_ci95'][1]:.2f}] / {s['false_positives']}/{s['non_matching_pairs']} "
                f"[{s['false_positive_ci95'][0]:.2f}, {s['false_positive_ci95'][1]:.2f}] (>= {s['min_inliers']}) |"
            )
    args.json.write_text(json.dumps(report, indent=2))
    print(f"\nwrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
