"""``vloc demo``: a complete map from data vloc generates itself, served locally.

1. generate the procedural town (textured mesh, deterministic from a seed);
2. render a street-level database from it (poses, intrinsics, geo-registration) and write it
   as a CSV dataset, plus a few query photos from poses *between* database views;
3. build the map (descriptors, Divide&Classify, local features, the scene for pose refinement);
4. localize one query in-process and check it lands where it was taken;
5. serve the map and print a request that localizes a demo photo.
"""

from __future__ import annotations

import json
import logging
import math
import time
from pathlib import Path

import numpy as np

from services.common.datasets import ImageRecord, write_csv
from services.common.geo import format_metres, haversine_m
from services.common.georegistration import GeoRegistration
from services.common.images import encode_jpeg

log = logging.getLogger("vloc.demo")
MAP_NAME = "demo-town"
SEED = 7
QUERIES = 6
# MCLoc's CPU preset needs ~10 s on two cores after the other stages: give the demo room
DEMO_BUDGET_MS = 30_000
QUERY_POSES_FILE = "query_poses.json"
# MCLoc runs on held-out database views fitting the refine stage's accuracy radius (seconds each;
# a dozen leave three score bins at 80 % coverage, index_builder/refine_calibration.py)
DEMO_REFINE_CALIBRATION_RUNS = 12
SCENE_GEO = GeoRegistration(45.0628, 7.6624, 240.0)  # the town stands in Turin


def vpr_name(lat: float, lon: float, heading: float, note: str) -> str:
    from services.common.geo import latlon_to_utm

    c = latlon_to_utm(lat, lon)
    # to 0.1 mm: eval reads a query's truth from its name, and a refined pose is judged against a
    # radius of 1-3 cm; the convention's usual 7 decimals (1.1 cm of latitude) and UTM to 1 cm
    # moved errors by up to 1 cm, across the radius for answers near it
    return (
        f"@{c.east:012.4f}@{c.north:012.4f}@{c.zone}@{c.letter}@{lat:.9f}@{lon:.9f}@@@{heading:03.0f}@@@@@{note}@.jpg"
    )


def generate_dataset(workdir: Path, queries: int = QUERIES) -> tuple[Path, Path, Path]:
    """Write the town, its street-level database (CSV + PNGs) and ``queries`` query photos (at
    most one per database view); returns (csv path, scene OBJ path, queries folder). The town and
    its database do not depend on ``queries``."""
    from services.pose.town import generate_town, render_street_database, street_pose, write_town

    if queries < 1:  # said before the town and its database are rendered
        raise ValueError(f"the demo renders at least one query, not {queries}")
    town = generate_town(seed=SEED, geo=SCENE_GEO)
    scene_path = write_town(town, workdir / "town")
    scene = town.scene()
    database = render_street_database(town, scene)
    image_dir = workdir / "database"
    image_dir.mkdir(parents=True, exist_ok=True)
    cam = database.camera
    records = []
    for name, image, geo in zip(database.names, database.images, database.geo_records()):
        path = image_dir / name.replace(".png", ".jpg")
        path.write_bytes(encode_jpeg(image, quality=92))
        records.append(
            ImageRecord.from_latlon(
                f"database/{path.name}",
                geo["lat"],
                geo["lon"],
                heading=geo["heading"],
                qvec=tuple(geo["qvec"]),
                tvec=tuple(geo["tvec"]),
                camera=cam.to_dict(),
            )
        )
    csv_path = workdir / "database.csv"
    write_csv(csv_path, records)

    # queries: photos taken near database views, as a visitor would: up to 2 m away, turned
    # by up to 12 degrees, not exactly where any database camera stood
    if queries > len(database.poses):
        raise ValueError(f"the demo town renders at most {len(database.poses)} queries (one per database view)")
    query_dir = workdir / "queries"
    query_dir.mkdir(exist_ok=True)
    rng = np.random.default_rng(SEED)
    poses = []
    for i in rng.choice(len(database.poses), size=queries, replace=False):
        x, y, _ = database.poses[i].center
        offset = rng.uniform(0.5, 2.0) * np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a)])
        heading = float(database.headings[i] + rng.uniform(-12, 12)) % 360
        poses.append(street_pose(float(x + offset[0]), float(y + offset[1]), heading))
    renders = scene.render(cam, poses).color
    truth = {}
    for i, (pose, image) in enumerate(zip(poses, renders)):
        geo = town.geo.pose_to_geo(pose)
        name = vpr_name(geo["lat"], geo["lon"], geo["heading"], f"query{i}")
        (query_dir / name).write_bytes(encode_jpeg(image, 92))
        truth[name] = {"qvec": list(pose.qvec), "tvec": list(pose.tvec), "camera": cam.to_dict()}
    # the queries' true poses and camera, beside (not in) the query folder: what pose benchmarks score against
    (workdir / QUERY_POSES_FILE).write_text(json.dumps(truth, indent=1))
    log.info("demo town: %d database images, %d queries under %s", len(records), len(poses), workdir)
    return csv_path, scene_path, query_dir


def build_demo_map(workdir: Path, maps_dir: Path):
    from index_builder.build import BuildOptions, build_map
    from services.common.mapstore import MapArtifact, list_map_names
    from services.descriptor.preprocessing import Preprocess
    from services.index.dnc import DnCConfig

    if MAP_NAME in list_map_names(maps_dir):
        log.info("demo map already built under %s (delete %s to rebuild)", maps_dir, workdir)
        return MapArtifact.open(maps_dir, MAP_NAME), workdir / "queries"
    csv_path, scene_path, queries = generate_dataset(workdir)
    # the renders are 320x240: describe them at their own size (upscaling synthetic views
    # adds cost, not detail)
    from services.rerank.config import get_preset

    geo = (SCENE_GEO.lat, SCENE_GEO.lon, SCENE_GEO.height)
    options = BuildOptions(
        preprocess=Preprocess("shorter_side", 240),
        dnc=DnCConfig(),
        rerank=get_preset("xfeat-mnn"),
        scene=scene_path,
        scene_geo=geo,
        refine_calibration_runs=DEMO_REFINE_CALIBRATION_RUNS,
        # the renders' SIFT lifted by the town's depth: PnP poses for MCLoc to start from (docs/sfm.md)
        sfm=True,
    )
    build_map(csv_path, maps_dir, MAP_NAME, options)
    return MapArtifact.open(maps_dir, MAP_NAME), queries


def check_demo(maps_dir: Path, queries: Path) -> Path:
    """Localize every demo query in-process and print, per query, which method produced the
    answer, its error against the query's true pose, what it states and how long it took;
    returns one that localizes within 25 m."""
    from services.common.datasets import read_vpr_folder
    from services.common.geometry import Pose, pose_errors
    from services.common.images import read_image_file
    from services.common.registry import MapRegistry
    from services.contracts.options import LocalizeOptions
    from services.contracts.stages import Stage
    from services.embedded import in_process_stages
    from services.gateway.cascade import Cascade

    registry = MapRegistry(maps_dir)
    cascade = Cascade(registry, in_process_stages(registry))
    truth = json.loads((queries.parent / QUERY_POSES_FILE).read_text())
    print(f"\n{'query':<7} {'answer':<15} {'method':<10} {'error':>16} {'states':>14} {'seconds':>8}")
    best, best_rank = None, None
    for record in read_vpr_folder(queries).records:
        rgb = read_image_file(queries / record.path)
        started = time.perf_counter()
        result = cascade.localize(rgb, LocalizeOptions(map=MAP_NAME, budget_ms=DEMO_BUDGET_MS))
        seconds = time.perf_counter() - started
        loc = result.location
        error = haversine_m(record.lat, record.lon, loc.lat, loc.lon) if loc else math.inf
        # the pose's method when the answer is the refined pose; else the stage whose answer stands
        refined = loc is not None and loc.stage == Stage.REFINE and result.pose is not None
        method = result.pose["method"] if refined else (loc.stage if loc else "-")
        if refined:
            true_pose = Pose(tuple(truth[record.path]["qvec"]), tuple(truth[record.path]["tvec"]))
            estimate = result.pose["world_to_camera"]
            metres, degrees = pose_errors(Pose(tuple(estimate["qvec"]), tuple(estimate["tvec"])), true_pose)
            shown = f"{format_metres(metres)} {degrees:.2f} deg"
        else:
            shown = format_metres(error)
        states = f"{format_metres(loc.accuracy_m)} @ {loc.confidence:.2f}" if loc else "-"
        print(f"{record.note:<7} {result.status:<15} {method:<10} {shown:>16} {states:>14} {seconds:>8.1f}")
        # the example to show: a query that went through every stage, then the closest
        rank = (not (result.status == "ok" and refined), error)
        if error <= 25 and (best_rank is None or rank < best_rank):
            best, best_rank = queries / record.path, rank
    print(
        "(error: against the query's true pose, and its rotation when refined; states: the answer's "
        "accuracy_m @ confidence, the probability that the truth lies within it)"
    )
    if best is None:
        raise RuntimeError("no demo query localized within 25 m: the demo map is broken")
    return best


def run_demo(workdir: Path, host: str, port: int, serve: bool = True) -> int:
    workdir = workdir.resolve()
    maps_dir = workdir / "maps"
    artifact, queries = build_demo_map(workdir, maps_dir)
    example = check_demo(maps_dir, queries)
    print(
        f"\ndemo map {artifact.name}/{artifact.version}: {len(artifact.images)} images, stages "
        + ", ".join(f"{k}={'yes' if v.available else 'no'}" for k, v in artifact.manifest.stages.items())
    )
    print(
        f"\nTry it (in another terminal):\n\n  curl -s -X POST 'http://{host}:{port}/localize?map={MAP_NAME}&budget_ms={DEMO_BUDGET_MS}' "
        f"-F 'image=@{example}'\n\n  .venv/bin/vloc localize '{example}' --budget-ms {DEMO_BUDGET_MS} --server http://{host}:{port}\n\n"
        f"or open http://{host}:{port}/ and drop a photo from {queries}\n"
    )
    if not serve:
        return 0
    import uvicorn

    from services.common.config import Settings
    from services.embedded import build_embedded_app

    settings = Settings(maps_dir=maps_dir, default_map=MAP_NAME, host=host, port=port)
    uvicorn.run(build_embedded_app(settings), host=host, port=port, log_level="warning")
    return 0
