"""``vloc build``, ``vloc eval`` and ``vloc calibrate``: the flags parsed into typed options,
the work done by :mod:`index_builder.build`, :mod:`index_builder.evaluate` and
:mod:`index_builder.calibrate`."""

from __future__ import annotations

from pathlib import Path

from index_builder.cli.args import (
    MAPS_DIR_HELP,
    UsageError,
    checked_options,
    parse_floats,
    parse_kv,
    parse_resize,
    positive_number,
)
from services.common.config import Settings
from services.common.manifest import DEFAULT_RADIUS_M, DEFAULT_SFM_FEATURES, SFM_FEATURES
from services.contracts.query_processing import DEFAULT_QUERY_PROCESSING, QueryProcessing


def build_options(args):
    """The ``vloc build`` flags as :class:`index_builder.build.BuildOptions` (what a queued
    build job carries too)."""
    from index_builder.build import BuildOptions
    from services.index.dnc import DnCConfig
    from services.rerank.config import FeatureConfig, get_preset

    # options of a part the build was not asked for would be read by nothing
    for config, wanted, needs in ((args.dnc_config, args.dnc, "--dnc"), (args.rerank_config, args.rerank, "--rerank")):
        if config and not wanted:
            raise UsageError(f"{needs}-config is read only with {needs}, which this build was not given")
    return BuildOptions(
        model=args.model,
        model_config=parse_kv(args.model_config),
        model_weights=args.model_weights,
        preprocess=parse_resize(args.resize) if args.resize else None,
        pca_dim=args.pca_dim,
        pca_whiten=args.pca_whiten,
        factory=args.index,
        rescore=args.rescore,
        batch_size=args.batch_size,
        chunk_size=args.chunk_size,
        version=args.version,
        dnc=DnCConfig(**checked_options(DnCConfig, args.dnc_config, "--dnc-config")) if args.dnc else None,
        dnc_top_n=args.top_cells,
        cell_lists=args.cell_lists,
        rerank=get_preset(args.rerank, **checked_options(FeatureConfig, args.rerank_config, "--rerank-config"))
        if args.rerank
        else None,
        rerank_k=args.rerank_k,
        scene=args.scene,
        scene_geo=parse_floats(args.scene_geo, 3, "--scene-geo") if args.scene_geo else None,
        sfm=args.sfm,
        colmap_model=args.colmap_model,
        sfm_features=args.sfm_features,
        refine_calibration_runs=args.refine_calibration_runs,
        refine_preset=args.refine_preset,
        make_current=not args.no_publish,
        progress=not args.quiet,
    )


def cmd_build(args, settings: Settings) -> int:
    if args.enqueue:
        from index_builder.build import check_build_request
        from index_builder.build_job import BuildJob
        from index_builder.cli.jobs import enqueue_build, require_redis

        if args.maps_dir:
            raise UsageError(
                "--maps-dir does not apply with --enqueue: a queued build is published into the "
                "worker's maps directory (`vloc worker --maps-dir DIR`)"
            )
        options = build_options(args)
        # the worker reads the same paths (compose runs this command in the worker's container)
        check_build_request(args.source, args.name, options)
        redis_url = require_redis(args, settings)
        return enqueue_build(BuildJob.create(args.source, args.name, options, args.image_root), redis_url)
    from index_builder.build import build_map

    result = build_map(args.source, args.maps_dir or settings.maps_dir, args.name, build_options(args), args.image_root)
    m = result.manifest
    print(
        f"{'wrote (not published)' if args.no_publish else 'published'} {m.name}/{m.version}: "
        f"{m.counts['images']} images, {m.descriptor.dim}-d, "
        f"index {m.index.factory}, {len(result.problems)} skipped, {result.seconds['total']:.1f} s"
    )
    print(f"  at {result.path}")
    if args.no_publish:
        print(
            f"  evaluate it: vloc eval QUERIES --map {m.name} --version {m.version}; publish it: vloc publish {m.name} {m.version}"
        )
    return 0


def version_summary(maps_dir, name: str, version: str) -> str:
    """What tells one version from another when choosing which to publish: when it was made,
    its images, its stages, and what its confidences were fit on."""
    from services.common.errors import VlocError
    from services.common.mapstore import MapArtifact

    try:
        manifest = MapArtifact.open(maps_dir, name, version, verify=False).manifest
    except VlocError as exc:  # listed, with why it cannot be served
        return f"(cannot be served: {exc.message})"
    stages = "/".join(stage for stage, availability in manifest.stages.items() if availability.available)
    calibrated = manifest.source.get("calibrated")
    fit = f"re-calibrated on {calibrated['count']} queries from {calibrated['from_version']}" if calibrated else "built"
    return f"{manifest.created_at[:16].replace('T', ' ')} UTC, {manifest.counts['images']} images, {stages}; {fit}"


def cmd_publish(args, settings: Settings) -> int:
    from services.common.errors import MapFormatError, MapNotFound
    from services.common.mapstore import current_version, list_versions, maps_available, maps_dir_hint, set_current

    maps_dir = args.maps_dir or settings.maps_dir
    versions = list_versions(maps_dir, args.map)
    if not versions:
        raise MapNotFound(
            f"unknown map '{args.map}'; {maps_available(maps_dir)}", server_detail=maps_dir_hint(maps_dir)
        )
    try:
        current = current_version(maps_dir, args.map)
    except (MapNotFound, MapFormatError):  # none published yet (--no-publish), or a CURRENT to mend
        current = None
    if args.version is None:
        for version in versions:
            print(f"{'*' if version == current else ' '} {version}  {version_summary(maps_dir, args.map, version)}")
        return 0
    if args.version not in versions:
        raise MapNotFound(f"map '{args.map}' has no version {args.version!r}; its versions: {', '.join(versions)}")
    set_current(maps_dir, args.map, args.version)
    print(f"published {args.map}/{args.version} (was {current or 'none'}); servers switch to it at their next request")
    return 0


def cmd_eval(args, settings: Settings) -> int:
    from index_builder.evaluate import evaluate, format_table
    from services.common.mapstore import MapArtifact

    if args.out and args.out.exists() and not args.out.is_dir():  # before the minutes of evaluation
        raise UsageError(f"--out {args.out} is a file; name a folder for eval.json and the plots (made if missing)")
    artifact = MapArtifact.open(args.maps_dir or settings.maps_dir, args.map, args.version)
    if args.sequence:
        return eval_sequence(args, artifact)
    report = evaluate(
        artifact,
        args.queries,
        args.threshold,
        out_dir=args.out,
        progress=not args.quiet,
        rerank=args.rerank,
        rerank_k=args.rerank_k,
        refine=args.refine,
        query_processing=[QueryProcessing(name) for name in dict.fromkeys(args.query_processing)],
    )
    print(format_table(report))
    if args.out:
        files = report["files"]
        print(f"wrote {files['json']}, {files['png']} and {files['reliability_png']}")
    else:
        print(NO_EVAL_FILES)
    return 0


NO_EVAL_FILES = "(no --out folder given: eval.json and the plots were not written)"


def eval_sequence(args, artifact) -> int:
    from index_builder.eval_sequence import evaluate_sequences, format_sequence_table

    report = evaluate_sequences(
        artifact, args.queries, args.sequence, args.threshold, args.out, args.database, progress=not args.quiet
    )
    print(format_sequence_table(report))
    if args.out:
        print(f"wrote {report['files']['json']} and {report['files']['png']}")
    else:
        print(NO_EVAL_FILES)
    return 0


def cmd_calibrate(args, settings: Settings) -> int:
    from index_builder.calibrate import calibrate_map

    result = calibrate_map(
        args.maps_dir or settings.maps_dir,
        args.map,
        args.queries,
        args.version,
        progress=not args.quiet,
        publish=not args.no_publish,
    )
    print(result.format())
    print(
        f"{'published' if not args.no_publish else 'wrote (not published)'} {result.artifact.name}/"
        f"{result.artifact.version}; evaluate it on other queries: vloc eval QUERIES --map {result.artifact.name}"
        + (f" --version {result.artifact.version}" if args.no_publish else "")
    )
    return 0


def add_parsers(sub) -> None:
    from services.descriptor.models import DEFAULT_MODEL, MODELS

    p = sub.add_parser(
        "build",
        help="build and publish a map from geotagged images",
        description="Read a dataset (VPR-named images, a CSV path,lat,lon[,heading], or EXIF GPS), "
        "extract global descriptors, build the FAISS index and publish the map atomically.",
    )
    p.add_argument("source", type=Path, help="image folder (VPR names or EXIF GPS) or CSV file")
    p.add_argument("--name", required=True, help="map name (letters, digits, . _ -)")
    p.add_argument("--maps-dir", type=Path, help=MAPS_DIR_HELP)
    p.add_argument("--image-root", type=Path, help="folder the CSV's paths are relative to (default: the CSV's folder)")
    p.add_argument(
        "--model", default=DEFAULT_MODEL, choices=list(MODELS), help=f"descriptor model (default {DEFAULT_MODEL})"
    )
    p.add_argument(
        "--model-config",
        nargs="*",
        metavar="KEY=VALUE",
        help="model options, e.g. level=s32 or backbone=resnet18 dim=512",
    )
    p.add_argument("--model-weights", help="local .pth for models that need one (CosPlace/EigenPlaces)")
    p.add_argument(
        "--resize",
        help="test-time preprocessing MODE[:SIZE[:MAX_UPSCALE]]: shorter_side, hard_resize, center_crop, none; "
        "shorter_side's third part bounds how much a small image is enlarged "
        "(default: the model's own; shorter_side:512:4 for effnet-lite0-gem, docs/speed.md)",
    )
    p.add_argument("--pca-dim", type=int, help="reduce descriptors with PCA fit on the database")
    p.add_argument("--pca-whiten", action="store_true", help="PCA-whitening instead of plain PCA")
    p.add_argument("--index", default="Flat", help="FAISS index factory string (Flat, IVF1024,PQ32, HNSW32, ...)")
    p.add_argument(
        "--rescore",
        type=int,
        default=200,
        help="exact re-score of this many candidates for compressed indexes and PQ cell lists",
    )
    p.add_argument("--dnc", action="store_true", help="train Divide&Classify cell classifiers (the classify stage)")
    p.add_argument(
        "--dnc-config",
        nargs="*",
        metavar="KEY=VALUE",
        help="D&C options: cell_size_m=20 group_side=2 min_images=10 head=aamc|ce scale=30 margin=0.2 "
        "epochs=4 heldout_fraction=0.1 prototype_index=HNSW16 prototype_search=efSearch=64 ...",
    )
    p.add_argument("--top-cells", type=int, default=10, help="cells searched after classification (default 10)")
    p.add_argument(
        "--cell-lists",
        default="Flat",
        metavar="CODEC",
        help="what the cell-restricted index stores per image: Flat (raw vectors, exact; default) or PQ<m> "
        "(m-byte codes re-scored exactly from the descriptors on disk, --rescore of them; maps of "
        "10k+ images)",
    )
    p.add_argument(
        "--rerank",
        metavar="PRESET",
        help="cache local features for the rerank stage: sift, rootsift, orb, xfeat-mnn, xfeat-lighterglue",
    )
    p.add_argument(
        "--rerank-config",
        nargs="*",
        metavar="KEY=VALUE",
        help="override preset fields, e.g. max_keypoints=1024 min_inliers=30",
    )
    p.add_argument("--rerank-k", type=int, default=10, help="candidates verified per query by default (default 10)")
    p.add_argument(
        "--scene", type=Path, help="mesh (.obj/.glb/.ply) or points3D.txt for the refine stage; needs database poses"
    )
    p.add_argument(
        "--scene-geo", metavar="LAT,LON,HEIGHT", help="WGS84 origin of the scene frame (x east, y north, z up)"
    )
    p.add_argument(
        "--sfm",
        action="store_true",
        help="structure from motion of the database images (pycolmap: SIFT, matching, incremental mapping, "
        "bundle adjustment) for the refine stage's PnP method; geo-registered from the images' GPS when it can be; "
        "a CSV with poses is triangulated from them, or lifted by the depth of its --scene mesh",
    )
    p.add_argument(
        "--sfm-features",
        choices=SFM_FEATURES,
        default=DEFAULT_SFM_FEATURES,
        help=f"--sfm's local features (default {DEFAULT_SFM_FEATURES}): xfeat reconstructs from XFeat keypoints and "
        "matches (the --rerank XFeat preset's extractor and matcher, else xfeat-mnn's) verified by COLMAP, and PnP "
        "matches the query's XFeat the same way",
    )
    p.add_argument(
        "--colmap-model",
        type=Path,
        metavar="DIR",
        help="an existing COLMAP model (cameras/images/points3D, .txt or .bin) of the database images for PnP: "
        "its poses are kept and the map's SIFT triangulated from them",
    )
    p.add_argument(
        "--refine-calibration-runs",
        type=int,
        default=0,
        metavar="N",
        help="refine N perturbed held-out posed images (a full MCLoc run each) to fit the refine stage's "
        "accuracy radius on its score; without it a refined pose states the previous stage's radius",
    )
    p.add_argument(
        "--refine-preset",
        default="cpu",
        metavar="PRESET",
        help="the --scene's MCLoc schedule (services/pose/mcloc.py PRESETS; default cpu; cpu-bf16: its finer "
        "stages in bf16, ~1.2x faster on CPUs with native bf16, refused elsewhere; cambridge: the thesis' "
        "schedule, needs ResNet-18 weights)",
    )
    p.add_argument("--batch-size", type=int, default=8, help="images per descriptor forward pass (default %(default)s)")
    p.add_argument(
        "--chunk-size",
        type=int,
        default=256,
        help="images per saved extraction chunk of a queued build (a re-run after a crash resumes from them)",
    )
    p.add_argument("--version", help="version name (default: a UTC timestamp)")
    p.add_argument("--no-publish", action="store_true", help="write the version but leave CURRENT as it is")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--enqueue", action="store_true", help="queue the build for a `vloc worker` instead of running it here"
    )
    p.add_argument("--redis-url", help="Redis holding the job queue (default $VLOC_REDIS_URL)")
    p.set_defaults(func=cmd_build, publishes=True)

    p = sub.add_parser(
        "publish",
        help="point a map at one of its versions (publish a --no-publish build, or roll back)",
        description="Switch a map's CURRENT to VERSION atomically: a build or calibration written with "
        "--no-publish goes live, or an earlier version comes back. Without VERSION, list the "
        "map's versions, * marking the published one.",
    )
    p.add_argument("map", help="the map's name")
    p.add_argument("version", nargs="?", help="the version to publish (default: list them)")
    p.add_argument("--maps-dir", type=Path, help=MAPS_DIR_HELP)
    p.set_defaults(func=cmd_publish)

    p = sub.add_parser(
        "eval",
        help="recall@N of a map on geotagged queries, with a table, JSON and a PNG",
        description="Localize every query with the cascade exactly as `vloc serve` answers it "
        "(in-process stages, until retrieve; with --rerank also until rerank) and score "
        "the answers' candidates: R@N. Also prints stage diagnostics that no answer is "
        "made of (the exhaustive index alone, the D&C classifier alone, its top cells "
        "always searched), and per stage the reliability of its answers: mean confidence "
        "against the fraction right, the expected calibration error and how often "
        "accuracy_m held (reliability.png: the diagrams). eval.json keeps every query's answer.",
    )
    p.add_argument("queries", type=Path, help="folder (or CSV) of geotagged query images")
    p.add_argument("--map", required=True, help="the published map's name")
    p.add_argument("--version", help="map version (default: the published one)")
    p.add_argument("--maps-dir", type=Path, help=MAPS_DIR_HELP)
    p.add_argument(
        "--threshold",
        type=positive_number,
        default=DEFAULT_RADIUS_M,
        help=f"metres within which a prediction is correct (default {DEFAULT_RADIUS_M:g})",
    )
    p.add_argument(
        "--out", type=Path, help="folder for eval.json and the plots (eval.png, reliability.png); none written without"
    )
    p.add_argument(
        "--rerank",
        action="store_true",
        help="also run the cascade until rerank (the map's local features) and report those answers",
    )
    p.add_argument("--rerank-k", type=int, help="candidates re-ranked per query (default: the map's, as the server)")
    p.add_argument(
        "--sequence",
        type=int,
        nargs="+",
        metavar="L",
        help="evaluate sequence methods over windows of L frames instead (e.g. --sequence 1 3 5 10): late "
        "fusion, normalised fusion, SeqSLAM, SeqVLAD, each forward, reversed and shuffled; the queries "
        "are a traversal (file order or timestamps); writes sequence.json and sequence.png to --out",
    )
    p.add_argument(
        "--database",
        type=Path,
        help="--sequence: the map's database images (default: the folder it was built from)",
    )
    p.add_argument(
        "--refine",
        action="store_true",
        help="also run the cascade until refine (the map's scene model; seconds per query) and report those answers",
    )
    p.add_argument(
        "--query-processing",
        nargs="+",
        choices=[p.value for p in QueryProcessing],
        default=[DEFAULT_QUERY_PROCESSING.value],
        metavar="NAME",
        help="retrieval's query pre/post-processing, one or several to compare in one run (the first is used "
        f"for every other row): {', '.join(QueryProcessing)} (default {DEFAULT_QUERY_PROCESSING}; "
        "docs/query_processing.md)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser(
        "calibrate",
        help="re-fit a map's confidences on geotagged queries (publishes a new version)",
        description="The build calibrates confidences on pseudo-queries of the map's own images, "
        "which cannot show where or in which season its queries will be taken. Given geotagged "
        "queries taken apart from the database, this re-fits the retrieval, Divide&Classify and "
        "re-ranking calibrations on them, each with the map's curve as its prior (weighed as the "
        "number of queries cross-validation on them supports: ten queries that agree with it "
        "leave it nearly as built, many that disagree replace it), and publishes a new map "
        "version (the map's files hard-linked, nothing of the database re-extracted). Evaluate "
        "on other queries (docs/calibration.md: about 30 are needed where the build's curve is off).",
    )
    p.add_argument("queries", type=Path, help="folder (or CSV) of geotagged query images, at least 10")
    p.add_argument("--map", required=True, help="the published map's name")
    p.add_argument("--version", help="version to start from (default: the published one)")
    p.add_argument("--maps-dir", type=Path, help=MAPS_DIR_HELP)
    p.add_argument("--no-publish", action="store_true", help="write the new version without switching CURRENT to it")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_calibrate, publishes=True)
