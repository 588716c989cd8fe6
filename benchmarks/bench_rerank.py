"""Re-ranking cost and discrimination on the shared real images.

1. Per-query re-rank time for K candidates, database features read from the memory-mapped store
   (query extracted once) versus re-extracted for every pair (the published protocol: both images
   of each pair extracted, then matched and verified), split into query extraction, feature
   loading, matching and verification, with the store's bytes per database image.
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


def time_cached(reranker: Reranker, query_rgb, candidate_ids) -> dict:
    result = reranker.rerank(query_rgb, candidate_ids)
    return dict(result.timings_ms)


def time_re_extracting(reranker: Reranker, query_rgb, candidates) -> dict:
    timings = {"query_extraction": 0.0, "database_extraction": 0.0, "matching": 0.0, "verification": 0.0}
    for _, rgb in candidates:
        started = time.perf_counter()
        query = reranker.extract(query_rgb)
        extracted_query = time.perf_counter()
        database = reranker.extract(rgb)
        extracted_database = time.perf_counter()
        _, matching_ms, verification_ms = reranker.verify_pair(query, database)
        timings["query_extraction"] += (extracted_query - started) * 1e3
        timings["database_extraction"] += (extracted_database - extracted_query) * 1e3
        timings["matching"] += matching_ms
        timings["verification"] += verification_ms
    timings["total"] = sum(timings.values())
    return timings


def mean_timings(runs: list[dict]) -> dict:
    return {key: statistics.fmean(run[key] for run in runs) for key in runs[0]}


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
            "false_positive_rate_at_threshold": float((negatives >= threshold).mean()),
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
    parser.add_argument("--queries", type=int, default=2, help="landmark queries timed per K (averaged)")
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
            expanded = candidates_for(database, max(args.ks))
            # the store holds each distinct image once per id, like a map's store
            store_input = list({image_id: rgb for image_id, rgb in expanded}.items())
            reader, build_s_per_image = build_store(reranker, store_input, Path(directory) / "store")
            cached_reranker = Reranker(preset, reader)
            entry = {
                "bytes_per_image": reader.bytes_per_image,
                "build_seconds_per_image": build_s_per_image,
                "keypoints_per_image": reader.header["num_keypoints"] / len(reader),
                "by_k": {},
            }
            for k in args.ks:
                candidates = expanded[:k]
                ids = [image_id for image_id, _ in candidates]
                cached = mean_timings([time_cached(cached_reranker, q, ids) for q in queries])
                fresh = mean_timings([time_re_extracting(reranker, q, candidates) for q in queries])
                ratio = fresh["total"] / cached["total"]
                entry["by_k"][k] = {"cached_ms": cached, "re_extracting_ms": fresh, "speedup": ratio}
                rows.append((preset, k, cached, fresh, ratio, reader.bytes_per_image))
                print(
                    f"{preset} K={k}: cached {cached['total']:.0f} ms, re-extracting {fresh['total']:.0f} ms, x{ratio:.1f}",
                    file=sys.stderr,
                    flush=True,
                )
        report["timing"][preset] = entry
        report["separation"][preset] = separation(preset, args.data)
        args.json.write_text(json.dumps(report, indent=2))  # after each preset: a long run keeps what it measured

    print(
        "| preset | K | cached total ms | query extr. | loading | matching | verification | re-extracting total ms | "
        "(query + db extr. / matching / verification) | speedup | store KB/image |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for preset, k, cached, fresh, ratio, bytes_per_image in rows:
        print(
            f"| {preset} | {k} | {cached['total']:.0f} | {cached['query_extraction']:.0f} | {cached['loading']:.1f} | "
            f"{cached['matching']:.0f} | {cached['verification']:.0f} | {fresh['total']:.0f} | "
            f"{fresh['query_extraction'] + fresh['database_extraction']:.0f} / {fresh['matching']:.0f} / "
            f"{fresh['verification']:.0f} | {ratio:.1f}x | {bytes_per_image / 1024:.1f} |"
        )
    print()
    print(
        "| preset | model | matching pairs: median / min inliers | non-matching: median / max | AUC | "
        "recall / false positives at min_inliers |"
    )
    print("|---|---|---|---|---|---|")
    for preset, models in report["separation"].items():
        for label, s in models.items():
            print(
                f"| {preset} | {label} | {s['matching_median']:.0f} / {s['matching_min']:.0f} (n={s['matching_pairs']}) | "
                f"{s['non_matching_median']:.0f} / {s['non_matching_max']:.0f} (n={s['non_matching_pairs']}) | "
                f"{s['auc']:.3f} | {s['recall_at_threshold']:.2f} / {s['false_positive_rate_at_threshold']:.2f} "
                f"(>= {s['min_inliers']}) |"
            )
    args.json.write_text(json.dumps(report, indent=2))
    print(f"\nwrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
