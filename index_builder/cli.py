"""The ``vloc`` command line: build and evaluate maps, serve them, query a server, run the demo."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

# FAISS's bundled OpenBLAS misdetects this class of CPU as an old core; naming the core type
# before numpy/faiss load makes batched search ~4x faster with identical results (REFERENCE.md).
# Only where nothing else set it: a user's or the machine's own setting wins.
if "OPENBLAS_CORETYPE" not in os.environ:
    os.environ["OPENBLAS_CORETYPE"] = "SkylakeX"

from services.common.config import Settings  # noqa: E402
from services.common.errors import VlocError  # noqa: E402

log = logging.getLogger("vloc")


def setup_logging(level: str = "INFO", json_lines: bool = False) -> None:
    from services.common.logs import configure

    configure(level, json_lines)


def parse_kv(items: list[str] | None) -> dict:
    """``key=value`` pairs from the command line; values are JSON when they parse (numbers,
    booleans), otherwise strings. Never ``eval``."""
    out = {}
    for item in items or []:
        if "=" not in item:
            raise SystemExit(f"expected key=value, got '{item}'")
        key, value = item.split("=", 1)
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def parse_floats(text: str, count: int, flag: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count:
        raise SystemExit(f"{flag} takes {count} comma-separated numbers, got '{text}'")
    return values


def parse_resize(text: str):
    from services.descriptor.preprocessing import Preprocess

    mode, _, size = text.partition(":")
    try:
        return Preprocess(mode=mode, size=int(size) if size else 512)
    except ValueError as exc:
        raise SystemExit(f"--resize: {exc} (examples: shorter_side:512, hard_resize:480, center_crop:384, none)")


def build_options(args):
    from index_builder.build import BuildOptions
    from services.index.dnc import DnCConfig
    from services.rerank.config import get_preset

    return BuildOptions(
        model=args.model, model_config=parse_kv(args.model_config), model_weights=args.model_weights,
        preprocess=parse_resize(args.resize), pca_dim=args.pca_dim, pca_whiten=args.pca_whiten,
        factory=args.index, rescore=args.rescore, batch_size=args.batch_size, version=args.version,
        dnc=DnCConfig(**parse_kv(args.dnc_config)) if args.dnc else None, dnc_top_n=args.top_cells,
        cell_lists=args.cell_lists,
        rerank=get_preset(args.rerank, **parse_kv(args.rerank_config)) if args.rerank else None, rerank_k=args.rerank_k,
        scene=args.scene, scene_geo=parse_floats(args.scene_geo, 3, "--scene-geo") if args.scene_geo else None,
        make_current=not args.no_publish, progress=not args.quiet,
    )


def cmd_build(args, settings: Settings) -> int:
    from index_builder.build import build_map

    if args.enqueue:
        return enqueue_build(args, settings)
    result = build_map(args.source, args.maps_dir or settings.maps_dir, args.name, build_options(args), args.image_root)
    m = result.manifest
    print(f"published {m.name}/{m.version}: {m.counts['images']} images, {m.descriptor['dim']}-d, "
          f"index {m.index['factory']}, {len(result.problems)} skipped, {result.seconds['total']:.1f} s")
    print(f"  at {result.path}")
    return 0


def enqueue_build(args, settings: Settings) -> int:
    """Queue this build for a ``vloc worker``: the job holds the build's parsed options, with
    paths made absolute; the worker writes into its own maps directory."""
    from services.common.jobs import JobQueue

    local_only = {"func", "command", "enqueue", "redis_url", "maps_dir", "log_level", "log_json", "quiet"}
    spec = {k: str(Path(v).resolve()) if isinstance(v, Path) else v for k, v in vars(args).items() if k not in local_only}
    job_id = JobQueue.from_url(require_redis(args, settings)).enqueue(spec)
    print(f"queued build job {job_id}: follow it with `vloc jobs {job_id}`")
    return 0


def require_redis(args, settings: Settings) -> str:
    url = getattr(args, "redis_url", None) or settings.redis_url
    if not url:
        raise SystemExit("error: no Redis to hold the job queue: pass --redis-url redis://HOST:6379/0 or set VLOC_REDIS_URL")
    return url


def run_build_job(spec: dict, settings: Settings) -> dict:
    """What a worker does with one job: the queued ``vloc build`` options, built here."""
    import argparse

    from index_builder.build import build_map

    defaults = build_parser().parse_args(["build", spec["source"], "--name", spec["name"], "--quiet"])
    args = argparse.Namespace(**{**vars(defaults), **spec})
    source, image_root = Path(args.source), Path(args.image_root) if args.image_root else None
    result = build_map(source, settings.maps_dir, args.name, build_options(args), image_root)
    m = result.manifest
    return {"map": m.name, "version": m.version, "images": m.counts["images"], "published": not args.no_publish,
            "skipped": len(result.problems), "seconds": round(result.seconds["total"], 1)}


def cmd_worker(args, settings: Settings) -> int:
    import signal
    import threading

    from services.common.jobs import JobQueue, publish_map_version, run_worker

    if args.maps_dir:
        settings = settings.model_copy(update={"maps_dir": args.maps_dir})
    queue = JobQueue.from_url(require_redis(args, settings))
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):  # finish the build in progress, take no new one
        signal.signal(sig, lambda *_: stop.set())
    log.info("worker: building queued maps into %s", settings.maps_dir)
    run_worker(queue, lambda spec: run_build_job(spec, settings),
               lambda name, version: publish_map_version(queue.client, name, version), stop)
    return 0


def cmd_jobs(args, settings: Settings) -> int:
    from services.common.jobs import JobQueue

    queue = JobQueue.from_url(require_redis(args, settings))
    if args.job_id:
        print(json.dumps(queue.get(args.job_id), indent=2))
        return 0
    for job in queue.recent(args.limit):
        outcome = job.get("error") or (f"{job['result']['map']}/{job['result']['version']}" if "result" in job else "")
        print(f"{job['id']}  {job['status']:<8} {job['spec']['name']:<16} {job['spec']['source'][-50:]:<50}  {outcome}")
    return 0


def cmd_probe(args, settings: Settings) -> int:
    """Exit 0 when the server is ready: a gRPC health check (``HOST:PORT``) or a GET of a URL."""
    if args.target.startswith(("http://", "https://")):
        import httpx

        try:
            ok = httpx.get(args.target, timeout=args.timeout).status_code == 200
        except httpx.HTTPError:
            ok = False
        print("SERVING" if ok else "NOT_SERVING")
        return 0 if ok else 1
    from services.common.grpc_service import check_health

    status = check_health(args.target, args.timeout)
    print(status)
    return 0 if status == "SERVING" else 1


def cmd_eval(args, settings: Settings) -> int:
    from index_builder.evaluate import evaluate, format_table
    from services.common.mapstore import MapArtifact

    artifact = MapArtifact.open(args.maps_dir or settings.maps_dir, args.map, args.version)
    report = evaluate(artifact, args.queries, args.threshold, out_dir=args.out, progress=not args.quiet,
                      rerank_k=args.rerank_k if args.rerank else None)
    print(format_table(report))
    if args.out:
        print(f"wrote {report['files']['json']} and {report['files']['png']}")
    return 0


def cmd_calibrate(args, settings: Settings) -> int:
    from index_builder.calibrate import calibrate_map

    result = calibrate_map(args.maps_dir or settings.maps_dir, args.map, args.queries, args.version,
                           progress=not args.quiet, publish=not args.no_publish)
    print(result.format())
    print(f"{'published' if not args.no_publish else 'wrote (not published)'} {result.artifact.name}/"
          f"{result.artifact.version}; evaluate it on other queries: vloc eval QUERIES --map {result.artifact.name}"
          + (f" --version {result.artifact.version}" if args.no_publish else ""))
    return 0


STAGE_PORTS = {"descriptor": 50061, "index": 50062, "rerank": 50063, "pose": 50064}


def cmd_serve(args, settings: Settings) -> int:
    import uvicorn

    settings = settings.model_copy(update={k: v for k, v in {
        "maps_dir": args.maps_dir, "default_map": args.map, "host": args.host,
        "port": args.port if args.role == "gateway" else None, "grpc_port": args.grpc_port,
        "metrics_port": args.metrics_port, "descriptor_addr": args.descriptor, "index_addr": args.index,
        "rerank_addr": args.rerank, "pose_addr": args.pose, "redis_url": args.redis_url}.items() if v is not None})
    if args.role != "gateway":
        return serve_stage(args.role, settings, args.port or settings.grpc_port or STAGE_PORTS[args.role])

    from services.gateway.server import build_distributed_app, build_embedded_app

    distributed = bool(settings.descriptor_addr or settings.index_addr)
    app = (build_distributed_app if distributed else build_embedded_app)(settings)
    public_grpc = None
    if settings.grpc_port:
        from services.gateway.grpc_api import public_grpc_server

        public_grpc = public_grpc_server(app.state.cascade, settings, app.state.default_map, settings.grpc_port).start()
        public_grpc.set_serving()
        log.info("public gRPC API vloc.v1.Localization on port %d", public_grpc.port)
    log.info("serving maps from %s on http://%s:%d (%s; web page at /, API docs at /docs, metrics at /metrics)",
             settings.maps_dir, settings.host, settings.port,
             "stages over gRPC" if distributed else "every stage in this process")
    # uvicorn stops on SIGTERM after the requests in flight finish (up to grace_s)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level="warning",
                timeout_graceful_shutdown=int(settings.grace_s))
    if public_grpc:
        public_grpc.stop(settings.grace_s)
    return 0


def serve_stage(role: str, settings: Settings, port: int) -> int:
    """One stage as a gRPC service (distributed deployment), metrics on ``--metrics-port``."""
    import importlib

    from services.common.metrics import serve_metrics

    if settings.metrics_port:
        serve_metrics(settings.metrics_port, settings.grpc_host)
    importlib.import_module(f"services.{role}.grpc_service").serve(settings, port)
    return 0


def cmd_localize(args, settings: Settings) -> int:
    import httpx

    params = {k: v for k, v in {"map": args.map, "until": args.until, "top_k": args.top_k,
                                "budget_ms": args.budget_ms}.items() if v is not None}
    if args.prior:
        lat, lon, radius = parse_floats(args.prior, 3, "--prior")
        params.update(prior_lat=lat, prior_lon=lon, prior_radius_m=radius)
    try:
        with open(args.image, "rb") as handle:
            response = httpx.post(f"{args.server.rstrip('/')}/localize", params=params,
                                  files={"image": (Path(args.image).name, handle)}, timeout=args.timeout)
    except httpx.HTTPError as exc:
        print(f"error: cannot reach {args.server}: {exc}. Is `vloc serve` running?", file=sys.stderr)
        return 2
    body = response.json()
    if args.json:
        body.pop("images", None)
        print(json.dumps(body, indent=2))
    elif "error" in body:
        print(f"error {response.status_code}: {body['error']['message']}", file=sys.stderr)
    else:
        print(describe_answer(body))
    return 0 if response.status_code == 200 else 1


def describe_answer(body: dict) -> str:
    lines = [f"status: {body['status']}  (map {body['map']['name']}/{body['map']['version']}, request {body['request_id']})"]
    loc = body.get("location")
    if loc:
        lines.append(f"location: {loc['lat']:.6f}, {loc['lon']:.6f}  within {loc['accuracy_m']:.1f} m "
                     f"(confidence {loc['confidence']:.2f}, from stage '{loc['stage']}')")
    if body.get("pose"):
        p = body["pose"]
        lines.append(f"pose: centre {[round(v, 3) for v in p['position']]} m, heading {p.get('heading_deg')}")
    for s in body["stages"]:
        lines.append(f"  {s['stage']:<9} {s['status']:<15} conf {s['confidence']:.2f} {s['ms']:8.1f} ms  {s['reason']}")
    for i, c in enumerate(body["candidates"][:5], 1):
        inl = f", {c['inliers']} inliers" if c.get("inliers") is not None else ""
        lines.append(f"  #{i} {c['path']}  sim {c['score']:.3f}{inl}")
    return "\n".join(lines)


def cmd_demo(args, settings: Settings) -> int:
    from index_builder.demo import run_demo

    return run_demo(Path(args.workdir), args.host, args.port, serve=not args.no_serve)


def build_parser() -> argparse.ArgumentParser:
    from services.descriptor.models import DEFAULT_MODEL, MODELS

    parser = argparse.ArgumentParser(prog="vloc", description="vloc: visual localization server and map builder.")
    parser.add_argument("--log-level", default=None, help="DEBUG, INFO (default), WARNING")
    parser.add_argument("--log-json", action="store_true", help="one JSON object per log line")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("build", help="build and publish a map from geotagged images",
                       description="Read a dataset (VPR-named images, a CSV path,lat,lon[,heading], or EXIF GPS), "
                                   "extract global descriptors, build the FAISS index and publish the map atomically.")
    p.add_argument("source", type=Path, help="image folder (VPR names or EXIF GPS) or CSV file")
    p.add_argument("--name", required=True, help="map name (letters, digits, . _ -)")
    p.add_argument("--maps-dir", type=Path, help="where maps live (default $VLOC_MAPS_DIR or ./maps)")
    p.add_argument("--image-root", type=Path, help="folder the CSV's paths are relative to (default: the CSV's folder)")
    p.add_argument("--model", default=DEFAULT_MODEL, choices=list(MODELS), help=f"descriptor model (default {DEFAULT_MODEL})")
    p.add_argument("--model-config", nargs="*", metavar="KEY=VALUE", help="model options, e.g. level=s32 or backbone=resnet18 dim=512")
    p.add_argument("--model-weights", help="local .pth for models that need one (CosPlace/EigenPlaces)")
    p.add_argument("--resize", default="shorter_side:512", help="test-time preprocessing MODE[:SIZE]: shorter_side, hard_resize, center_crop, none")
    p.add_argument("--pca-dim", type=int, help="reduce descriptors with PCA fit on the database")
    p.add_argument("--pca-whiten", action="store_true", help="PCA-whitening instead of plain PCA")
    p.add_argument("--index", default="Flat", help="FAISS index factory string (Flat, IVF1024,PQ32, HNSW32, ...)")
    p.add_argument("--rescore", type=int, default=200, help="exact re-score of this many candidates for compressed indexes and PQ cell lists")
    p.add_argument("--dnc", action="store_true", help="train Divide&Classify cell classifiers (the classify stage)")
    p.add_argument("--dnc-config", nargs="*", metavar="KEY=VALUE",
                   help="D&C options: cell_size_m=20 group_side=2 min_images=10 head=aamc|ce scale=30 margin=0.2 "
                        "epochs=4 heldout_fraction=0.1 prototype_index=HNSW16 prototype_search=efSearch=64 ...")
    p.add_argument("--top-cells", type=int, default=10, help="cells searched after classification (default 10)")
    p.add_argument("--cell-lists", default="Flat", metavar="CODEC",
                   help="what the cell-restricted index stores per image: Flat (raw vectors, exact; default) or PQ<m> "
                        "(m-byte codes re-scored exactly from the descriptors on disk, --rescore of them; maps of "
                        "10k+ images)")
    p.add_argument("--rerank", metavar="PRESET", help="cache local features for the rerank stage: sift, rootsift, orb, "
                                                   "xfeat-mnn, xfeat-lighterglue")
    p.add_argument("--rerank-config", nargs="*", metavar="KEY=VALUE", help="override preset fields, e.g. max_keypoints=1024 min_inliers=30")
    p.add_argument("--rerank-k", type=int, default=10, help="candidates verified per query by default (default 10)")
    p.add_argument("--scene", type=Path, help="mesh (.obj/.glb/.ply) or points3D.txt for the refine stage; needs database poses")
    p.add_argument("--scene-geo", metavar="LAT,LON,HEIGHT", help="WGS84 origin of the scene frame (x east, y north, z up)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--version", help="version name (default: a UTC timestamp)")
    p.add_argument("--no-publish", action="store_true", help="write the version but leave CURRENT as it is")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--enqueue", action="store_true", help="queue the build for a `vloc worker` instead of running it here")
    p.add_argument("--redis-url", help="Redis holding the job queue (default $VLOC_REDIS_URL)")
    p.set_defaults(func=cmd_build)

    p = sub.add_parser("eval", help="recall@N of a map on geotagged queries, with a table, JSON and a PNG")
    p.add_argument("queries", type=Path, help="folder (or CSV) of geotagged query images")
    p.add_argument("--map", required=True)
    p.add_argument("--version", help="map version (default: the published one)")
    p.add_argument("--maps-dir", type=Path)
    p.add_argument("--threshold", type=float, default=25.0, help="metres within which a prediction is correct (default 25)")
    p.add_argument("--out", type=Path, help="folder for eval.json and eval.png")
    p.add_argument("--rerank", action="store_true", help="also report R@N after re-ranking with the map's local features")
    p.add_argument("--rerank-k", type=int, default=10, help="candidates re-ranked per query (default 10)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("calibrate", help="re-fit a map's confidences on geotagged queries (publishes a new version)",
                       description="The build calibrates confidences on the map's own images, which makes them "
                                   "optimistic. Given geotagged queries taken apart from the database, this re-fits "
                                   "the retrieval, Divide&Classify and re-ranking calibrations on them and publishes "
                                   "a new map version (the map's files hard-linked, nothing of the database "
                                   "re-extracted). Evaluate on other queries.")
    p.add_argument("queries", type=Path, help="folder (or CSV) of geotagged query images, at least 10")
    p.add_argument("--map", required=True)
    p.add_argument("--version", help="version to start from (default: the published one)")
    p.add_argument("--maps-dir", type=Path)
    p.add_argument("--no-publish", action="store_true", help="write the new version without switching CURRENT to it")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("serve", help="serve maps: the gateway (REST + gRPC) or one stage service (gRPC)",
                       description="`vloc serve` runs the gateway with every stage in this process (embedded). "
                                   "Given stage addresses, the gateway calls the stages over gRPC instead "
                                   "(distributed, docs/distributed.md); `vloc serve descriptor|index|rerank|pose` "
                                   "runs one stage service.")
    p.add_argument("role", nargs="?", default="gateway", choices=["gateway", *STAGE_PORTS], help="what to serve")
    p.add_argument("--maps-dir", type=Path)
    p.add_argument("--map", help="default map for requests that name none")
    p.add_argument("--host", help="gateway: REST interface (stage services listen on $VLOC_GRPC_HOST)")
    p.add_argument("--port", type=int, help=f"gateway: REST port (8000); stage: gRPC port ({STAGE_PORTS})")
    p.add_argument("--grpc-port", type=int, help="gateway: port of the public gRPC API vloc.v1.Localization")
    p.add_argument("--metrics-port", type=int, help="stage service: Prometheus metrics port (the gateway serves /metrics)")
    for stage in STAGE_PORTS:
        p.add_argument(f"--{stage}", metavar="HOST:PORT", help=f"gateway: address of the {stage} service")
    p.add_argument("--redis-url", help="Redis for the shared cache, the build queue and map notifications")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("worker", help="run queued map builds (vloc build --enqueue) and announce published maps")
    p.add_argument("--maps-dir", type=Path, help="where the maps are written (the servers' shared maps directory)")
    p.add_argument("--redis-url")
    p.set_defaults(func=cmd_worker)

    p = sub.add_parser("jobs", help="list recent build jobs, or show one")
    p.add_argument("job_id", nargs="?", help="a job id printed by `vloc build --enqueue`")
    p.add_argument("--limit", type=int, default=20)
    p.add_argument("--redis-url")
    p.set_defaults(func=cmd_jobs)

    p = sub.add_parser("probe", help="exit 0 when a server is ready (gRPC health check, or HTTP GET of a URL)")
    p.add_argument("target", help="HOST:PORT of a gRPC service, or a URL such as http://127.0.0.1:8000/readyz")
    p.add_argument("--timeout", type=float, default=2.0)
    p.set_defaults(func=cmd_probe)

    p = sub.add_parser("localize", help="send a photo to a running server and print the answer")
    p.add_argument("image", help="photo to localize")
    p.add_argument("--server", default="http://127.0.0.1:8000")
    p.add_argument("--map")
    p.add_argument("--until", choices=["classify", "retrieve", "rerank", "refine"])
    p.add_argument("--top-k", type=int)
    p.add_argument("--budget-ms", type=int)
    p.add_argument("--prior", help="LAT,LON,RADIUS_M: only consider candidates within the radius")
    p.add_argument("--timeout", type=float, default=60.0)
    p.add_argument("--json", action="store_true", help="print the raw JSON answer")
    p.set_defaults(func=cmd_localize)

    p = sub.add_parser("demo", help="generate a demo map from data vloc makes itself, serve it, print an example")
    p.add_argument("--workdir", default="demo", help="where the demo's images and maps go (default ./demo)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--no-serve", action="store_true", help="build and check the demo map, then exit")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    settings = Settings()
    setup_logging(args.log_level or settings.log_level, args.log_json or settings.log_json)
    if settings.torch_threads:
        import torch

        torch.set_num_threads(settings.torch_threads)
    try:
        return args.func(args, settings)
    except VlocError as exc:
        print(f"error: {exc.message}", file=sys.stderr)
        return 2
    except (ValueError, FileExistsError) as exc:  # bad option values: say what, not a traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: nothing was published", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
