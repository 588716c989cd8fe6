"""Does a map-adaptive head help? (issue 12, item 4: ``vloc build --adapt``, kept only if it helps
on held-out queries of another traversal or another time.)

The head is what CosPlace trains on top of a frozen trunk, in its cheapest form: a linear
projection of the frozen global descriptor (EfficientNet-Lite0 + GeM, the default model), then
L2 normalisation, trained with CosPlace's large-margin cosine loss (CosFace, s = 30, m = 0.4)
to classify each database image into its geographic group (square UTM cells of ``--cell-m``).
What the map has to train on is its own images: every database image plus ``--views``
perturbed copies of it (the pseudo-query perturbations of ``index_builder/pseudo_queries.py``:
crops, scale, exposure, colour, blur, occluders, noise; seeds 10, 11, ... so none is a
calibration pseudo-query). The projection starts at the training descriptors' principal
directions, so the untrained start (``epochs 0``) is PCA to the same dimension: the control
that separates what training adds from what the dimension reduction does.

Scored on the fixtures' real queries, which the head never sees (the corridor's second
traversal, Nordland's winter against its summer map, other photographers' landmark photos):
exhaustive cosine search, R@1/5/10 at 25 m with counts.

    .venv/bin/python benchmarks/bench_adapt.py --data ../shared/data --cache /tmp/adapt \\
        --out docs/bench/adapt.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_preprocess import recall, write_report  # noqa: E402

from index_builder.build import extract_dataset, read_dataset_image  # noqa: E402
from index_builder.pseudo_queries import perturbed_images  # noqa: E402
from services.common.datasets import Dataset, load_dataset  # noqa: E402
from services.descriptor.extractor import DescriptorExtractor  # noqa: E402
from services.descriptor.models import DEFAULT_MODEL, MODELS, build_model  # noqa: E402
from services.descriptor.runtime import make_network  # noqa: E402

COSFACE_SCALE, COSFACE_MARGIN = 30.0, 0.4  # CosPlace's defaults
# per fixture: the head's output dimensions (at most the training set's size, where the PCA
# start is defined); landmarks has 18 database images, 5 places
DIMS = {"corridor": (128, 256), "landmarks": (8, 16), "nordland": (128, 256)}


def descriptors(name: str, db: Dataset, queries: Dataset, views: int, cache: Path | None) -> dict:
    """Database, query and perturbed-view descriptors of one fixture (cached: extraction is most
    of the run on 2 cores)."""
    path = cache / f"{name}-{len(db)}-{views}.npz" if cache else None
    if path and path.exists():
        return dict(np.load(path))
    model, _ = build_model(DEFAULT_MODEL)
    extractor = DescriptorExtractor(make_network(model, DEFAULT_MODEL), MODELS[DEFAULT_MODEL].preprocess)
    rows = np.arange(len(db))
    out = {
        "database": extract_dataset(db, extractor, progress=True),
        "queries": extract_dataset(queries, extractor, progress=True),
        "views": np.stack(
            [
                extractor.extract_many(perturbed_images(rows, lambda i: read_dataset_image(db, i), seed=10 + v)[0])
                for v in range(views)
            ]
        ),
    }
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **out)
    return out


def groups(db: Dataset, cell_m: float) -> np.ndarray:
    """CosPlace's classes: the square UTM cell of each database image (zone included)."""
    keys = [(r.zone, r.letter, int(r.east // cell_m), int(r.north // cell_m)) for r in db.records]
    ids = {key: i for i, key in enumerate(sorted(set(keys)))}
    return np.array([ids[key] for key in keys])


def train_head(train: np.ndarray, labels: np.ndarray, dim: int, epochs: int, seed: int = 0):
    """A linear head ``x -> normalise((x - mean) @ W.T)`` trained with CosFace over ``labels``;
    ``W`` starts at the top ``dim`` principal directions of ``train``."""
    torch.manual_seed(seed)
    mean = train.mean(axis=0)
    _, _, vt = np.linalg.svd(train - mean, full_matrices=False)
    weight = torch.nn.Parameter(torch.from_numpy(vt[:dim].copy()))
    classes = torch.nn.Parameter(torch.randn(int(labels.max()) + 1, dim) * 0.01)
    optimiser = torch.optim.Adam([weight, classes], lr=1e-3, weight_decay=1e-4)
    x, y = torch.from_numpy(train - mean), torch.from_numpy(labels)
    loss = None  # no epoch, no loss (JSON has no NaN)
    for _ in range(epochs):
        for batch in torch.randperm(len(x)).split(64):
            cosine = F.normalize(x[batch] @ weight.T, dim=1) @ F.normalize(classes, dim=1).T
            margin = COSFACE_MARGIN * F.one_hot(y[batch], classes.shape[0])
            step = F.cross_entropy(COSFACE_SCALE * (cosine - margin), y[batch])
            optimiser.zero_grad()
            step.backward()
            optimiser.step()
            loss = step.item()
    projection = weight.detach().numpy()

    def apply(descs: np.ndarray) -> np.ndarray:
        out = (descs - mean) @ projection.T
        return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)

    return apply, loss


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("../shared/data"))
    ap.add_argument("--fixtures", nargs="+", default=["corridor", "landmarks", "nordland"])
    ap.add_argument("--nordland", type=int, default=900, help="frames of each Nordland season (a contiguous stretch)")
    ap.add_argument("--views", type=int, default=3, help="perturbed copies of each database image to train on")
    ap.add_argument("--cell-m", type=float, default=25.0, help="side of the square geographic groups")
    ap.add_argument("--epochs", type=int, nargs="+", default=[0, 10, 30])
    ap.add_argument("--cache", type=Path, help="folder for the extracted descriptors")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()

    results = []
    for name in args.fixtures:
        db, queries = load_dataset(args.data / name / "database"), load_dataset(args.data / name / "queries")
        views = args.views
        if name == "nordland":
            db.records, queries.records = db.records[: args.nordland], queries.records[: args.nordland]
            views = min(views, 2)  # 900 x 2 views is already 30 min of extraction under load
        descs = descriptors(name, db, queries, views, args.cache)
        labels = groups(db, args.cell_m)
        train = np.concatenate([descs["database"][None], descs["views"]]).reshape(-1, descs["database"].shape[1])
        row = {"fixture": name, "database": len(db), "queries": len(queries), "groups": int(labels.max()) + 1}
        results.append(
            {
                **row,
                "head": "none (the off-the-shelf descriptor)",
                **recall(db, queries, descs["database"], descs["queries"]),
            }
        )
        print(json.dumps(results[-1]), flush=True)
        for dim in DIMS[name]:
            for epochs in args.epochs:
                start = time.perf_counter()
                head, loss = train_head(train, np.tile(labels, 1 + views), dim, epochs)
                results.append(
                    {
                        **row,
                        "head": f"linear {dim}-d, {epochs} epochs" + (" (= PCA, the control)" if epochs == 0 else ""),
                        "final_loss": loss,
                        "train_s": time.perf_counter() - start,
                        **recall(db, queries, head(descs["database"]), head(descs["queries"])),
                    }
                )
                print(json.dumps(results[-1]), flush=True)
    write_report(results, args.out)


if __name__ == "__main__":
    main()
