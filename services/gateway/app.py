"""The REST gateway: ``POST /localize`` and friends, over a :class:`Cascade`.

The transport only decodes, validates and serialises; the algorithm lives in the cascade and
the stage services.
"""

from __future__ import annotations

import base64
import json
import logging
import time
from dataclasses import asdict, replace
from pathlib import Path

from fastapi import Depends, FastAPI, File, Form, Query, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.exceptions import HTTPException as StarletteHTTPException

from services.common import metrics
from services.common.admission import Admission
from services.common.cache import Cache, answer_key, lookup, make_cache
from services.common.config import Settings
from services.common.errors import ImageTooLarge, InvalidOption, MapNotFound, NotFound, VlocError, without_paths
from services.common.jobs import JobQueue
from services.common.logs import REQUEST_ID_KEY, request_id_or_new
from services.common.mapstore import VERSION_NAME, read_thumbnail
from services.common.registry import MapRegistry
from services.contracts.options import LocalizeOptions
from services.contracts.query_processing import QueryProcessing
from services.contracts.results import LocalizeResult
from services.contracts.stages import Stage, Stages, StageStatus
from services.gateway.auth import Auth, install, install_cors, request_key
from services.gateway.cascade import Cascade
from services.gateway.descriptor_cache import CachedDescriptor
from services.gateway.disconnect import watching_disconnect
from services.gateway.schemas import (
    ErrorOut,
    LocalizeOut,
    declared_form_fields,
    describe_localize_inputs,
    finite_or_null,
    refuse_undeclared_inputs,
)
from services.gateway.sequence_api import install_sequence_routes

log = logging.getLogger("vloc.gateway")
STATIC = Path(__file__).parent / "static"


def error_response(exc: VlocError, request_id: str | None = None) -> JSONResponse:
    """The error as a client sees it; what only the operator is told (a path) goes to the log."""
    if exc.has_server_detail:
        log.info("answered %s: %s", exc.code, exc.operator_message, extra={"request_id": request_id})
    body = {"error": exc.to_dict()}
    if request_id:
        body["request_id"] = request_id
    return JSONResponse(body, status_code=exc.http_status, headers=exc.headers())


# Starlette's own refusals, said as vloc says its errors (a code to switch on, a message to act on)
HTTP_ERRORS = {
    400: (
        "invalid_request",
        "the request body could not be parsed ({detail}); send multipart/form-data with the parts {fields}",
    ),
    404: ("not_found", "no endpoint {method} {path}; the API is listed at /docs"),
    405: ("method_not_allowed", "{path} does not take {method} (see the Allow header, and /docs)"),
}


# answers worth remembering: a degraded or failed one must not outlive the outage that caused it
CACHEABLE_STATUSES = ("ok", "low_confidence", "no_match")  # AnswerStatus values


def field_error_message(error: dict) -> str:
    """A form field's validation error for the person who sent it: a photo sent as a text field
    (curl's ``-F image=photo.jpg``, without the ``@`` that sends the file) read "Value error,
    Expected UploadFile, received: <class 'str'>"."""
    if "Expected UploadFile" in error["msg"]:
        return (
            "this is a text field, not a file: send the photo's bytes as a file part "
            "(curl -F image=@photo.jpg; without the @ curl sends the text after the =)"
        )
    return error["msg"]


def create_gateway_app(settings: Settings, registry: MapRegistry, stages: Stages) -> FastAPI:
    """The gateway over ``stages`` (in this process or gRPC clients): descriptors cached (in
    Redis when ``settings.redis_url`` names one, else in memory) and, with Redis, the build
    queue behind ``GET /jobs``. The embedded and the distributed wiring both end here."""
    cache = make_cache(settings.cache_ttl_s, settings.redis_url)
    if cache:
        stages = replace(stages, descriptor=CachedDescriptor(stages.descriptor, cache))
    jobs = JobQueue.for_requests(settings.redis_url) if settings.redis_url else None
    return create_app(settings, Cascade(registry, stages), cache, jobs)


def create_app(settings: Settings, cascade: Cascade, cache: Cache | None = None, jobs=None) -> FastAPI:
    """``cache``: answers by (image bytes, map version, options); ``jobs``: the build queue
    (:class:`services.common.jobs.JobQueue`, distributed deployment) behind ``GET /jobs/{id}``."""
    app = FastAPI(
        title="vloc",
        version="0.1.0",
        description="Where was this picture taken? POST a photo to /localize; the cascade answers with a "
        "location (and a 6-DoF pose where the map has a 3D model), its accuracy and confidence.",
    )
    app.state.cascade = cascade
    # at most max_in_flight localizations at once, REST and the public gRPC API together
    app.state.admission = admission = Admission("gateway", settings.max_in_flight, settings.max_queued)
    app.state.readiness = None  # a MapReadiness once `vloc serve` starts the warm-up (gateway/warmup.py)
    generated_openapi = app.openapi  # the document states the inputs /localize really accepts
    app.openapi = lambda: app.openapi_schema or describe_localize_inputs(generated_openapi(), app.routes)
    registry = cascade.registry
    # API keys (VLOC_AUTH): registered before the request-id middleware below, so it runs inside it
    auth = Auth.from_settings(settings)
    install(app, auth, error_response)

    @app.exception_handler(VlocError)
    async def vloc_error(request: Request, exc: VlocError):
        return error_response(exc, getattr(request.state, "request_id", None))

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        # what Starlette answers before a handler runs (no such path, a method the path does not
        # take, a multipart body it cannot parse) in the same {"error": ...} shape as the rest
        code, template = HTTP_ERRORS.get(exc.status_code, (f"http_{exc.status_code}", "{detail}"))
        fields = ", ".join(map(repr, declared_form_fields(request))) or "the endpoint declares (/docs)"
        message = template.format(method=request.method, path=request.url.path, detail=exc.detail, fields=fields)
        body = {"error": {"code": code, "message": message}}
        if rid := getattr(request.state, "request_id", None):
            body["request_id"] = rid
        return JSONResponse(body, status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        parts = [
            f"{'.'.join(str(p) for p in e['loc'] if p not in ('query', 'body'))}: {field_error_message(e)}"
            for e in exc.errors()
        ]
        return error_response(
            InvalidOption("invalid request: " + "; ".join(parts)), getattr(request.state, "request_id", None)
        )

    @app.middleware("http")
    async def request_id_and_size_limit(request: Request, call_next):
        try:
            request.state.request_id = request_id_or_new(request.headers.get(REQUEST_ID_KEY))
        except VlocError as exc:  # answered under an id of the server's, as every answer is
            request.state.request_id = request_id_or_new(None)
            refused = error_response(exc, request.state.request_id)
            refused.headers[REQUEST_ID_KEY] = request.state.request_id
            return refused
        length = request.headers.get("content-length")
        # refuse an oversized body before reading it (the multipart parser would spool it)
        if length and length.isdigit() and int(length) > settings.max_upload_bytes + 64 * 1024:
            return error_response(
                ImageTooLarge(
                    f"the request is {length} bytes (the photo and the form around it); a photo may have "
                    f"{settings.max_upload_bytes} bytes. Resize or recompress the photo."
                ),
                request.state.request_id,
            )
        start = time.perf_counter()
        response = await call_next(request)
        response.headers[REQUEST_ID_KEY] = request.state.request_id
        log.info(
            "%s %s -> %d in %.1f ms",
            request.method,
            request.url.path,
            response.status_code,
            (time.perf_counter() - start) * 1000,
            extra={"request_id": request.state.request_id},
        )
        return response

    @app.get("/", include_in_schema=False)
    def index_page():
        return FileResponse(STATIC / "index.html")

    @app.get("/healthz", summary="liveness: the process answers")
    def healthz():
        return {"status": "ok"}

    @app.get(
        "/readyz",
        summary="readiness: the maps are loaded and warm; at least one can be served",
        responses={503: {"description": "not ready yet: the reason is in the body"}},
    )
    def readyz():
        if app.state.readiness is not None:
            ready, body = app.state.readiness.report()
            return body if ready else JSONResponse(body, 503)
        names = registry.names()
        if not names:
            log.warning("not ready: no map is published under %s", registry.maps_dir)
            return JSONResponse({"status": "not_ready", "reason": "no map is published yet"}, 503)
        return {"status": "ready", "maps": names}

    @app.get(
        "/maps",
        summary="published maps with their current version and stages",
        dependencies=[Depends(refuse_undeclared_inputs)],
        responses={422: {"model": ErrorOut}},
    )
    def maps(request: Request):
        out = []
        for name in registry.names():
            if not auth.visible(request_key(request), name):  # a key sees the maps it may query
                continue
            try:
                m = registry.get(name).manifest
            except VlocError as exc:
                out.append({"name": name, "error": exc.to_dict()})
                continue
            out.append(
                {
                    "name": name,
                    "version": m.version,
                    "images": m.counts["images"],
                    "created_at": m.created_at,
                    "model": m.model.name,
                    "stages": {k: v.model_dump() for k, v in m.stages.items()},
                    "default": name == default_map(),
                }
            )
        return {"maps": out}

    @app.get(
        "/maps/{name}/images/{image_id}/thumbnail",
        summary="JPEG thumbnail of a database image",
        dependencies=[Depends(refuse_undeclared_inputs)],
        responses={200: {"content": {"image/jpeg": {}}}, 404: {"model": ErrorOut}, 422: {"model": ErrorOut}},
    )
    def thumbnail(
        request: Request,
        name: str,
        image_id: int,
        version: str | None = Query(
            None, pattern=VERSION_NAME.pattern, description="a version of the map (default: the published one)"
        ),
    ):
        auth.authorize(request_key(request), name)
        return Response(
            read_thumbnail(registry.get(name, version), image_id),
            media_type="image/jpeg",
            headers={"cache-control": "public, max-age=86400"},
        )

    def default_map() -> str | None:
        if settings.default_map:
            return settings.default_map
        names = registry.names()
        return names[0] if len(names) == 1 else None

    app.state.default_map = default_map  # the public gRPC API resolves maps the same way
    install_sequence_routes(app, settings, cascade, auth, admission, default_map, lambda r: validated(to_response(r)))

    @app.post(
        "/localize",
        response_model=LocalizeOut,
        response_model_exclude_none=True,
        summary="localize a photo",
        dependencies=[Depends(refuse_undeclared_inputs)],
        responses={
            400: {"model": ErrorOut},
            404: {"model": ErrorOut},
            413: {"model": ErrorOut},
            422: {"model": ErrorOut},
            429: {"model": ErrorOut, "description": "overloaded: more localizations in flight than the server admits"},
            503: {"model": LocalizeOut, "description": "no answer: a stage the cascade needed is down"},
        },
    )
    def localize(
        request: Request,
        image: UploadFile = File(..., description="JPEG, PNG or WebP photo"),
        options: str | None = Form(
            None, description="JSON object with the options below; its fields override the query parameters"
        ),
        map: str | None = Query(None, description=_doc("map")),
        until: Stage | None = Query(None, description=_doc("until")),
        budget_ms: int | None = Query(None, description=_doc("budget_ms") + " (default: the server's)"),
        top_k: int | None = Query(None, description=_doc("top_k")),
        top_cells: int | None = Query(None, description=_doc("top_cells")),
        rerank_k: int | None = Query(None, description=_doc("rerank_k")),
        prior_lat: float | None = Query(None, description="GPS prior: latitude (with prior_lon and prior_radius_m)"),
        prior_lon: float | None = Query(None, description="GPS prior: longitude"),
        prior_radius_m: float | None = Query(None, description="GPS prior: radius in metres; " + _doc("prior")),
        matches_png: bool | None = Query(None, description=_doc("matches_png")),
        query_processing: QueryProcessing | None = Query(None, description=_doc("query_processing")),
    ):
        request_id = request.state.request_id
        query = {
            "map": map,
            "until": until,
            "budget_ms": budget_ms,
            "top_k": top_k,
            "top_cells": top_cells,
            "rerank_k": rerank_k,
            "matches_png": matches_png,
            "query_processing": query_processing,
        }
        opts = parse_options(options, query, (prior_lat, prior_lon, prior_radius_m), settings.default_budget_ms)
        name = opts.map or default_map()
        if not name:
            raise MapNotFound(f"name a map with ?map=... (vloc localize: --map NAME); {registry.available()}")
        auth.authorize(request_key(request), name)
        opts = opts.model_copy(update={"map": name})
        data = image.file.read(settings.max_upload_bytes + 1)
        start = t = time.perf_counter()
        cached = (
            lookup(cache, "answer", answer_key(data, cascade.resolve(name)[0], opts.model_dump(mode="json")))
            if cache
            else None
        )
        if cached is not None:
            body = {
                **json.loads(cached),
                "request_id": request_id,
                "timings_ms": {"cache": round((time.perf_counter() - t) * 1000, 2)},
            }
            return JSONResponse(body, status_code=200, headers={"x-vloc-cache": "hit"})
        # beyond the limit: 429 at once (cache hits pass)
        with admission.slot(opts.budget_ms / 1000, "rest"), watching_disconnect(request) as gone:
            result = cascade.localize_photo(
                data, opts, request_id, settings.max_upload_bytes, settings.max_image_pixels, gone
            )
        if gone.is_set():
            log.info(
                "the client went away before its answer: stages after that not run (%s)",
                ", ".join(f"{r.stage} {r.status}" for r in result.stages),
                extra={"request_id": request_id},
            )
        body = validated(to_response(result))
        metrics.LOCALIZE_SECONDS.labels("rest", result.status).observe(time.perf_counter() - start)
        if cache and result.status in CACHEABLE_STATUSES:
            cache.set(
                answer_key(data, result.map, opts.model_dump(mode="json")), json.dumps(body, allow_nan=False).encode()
            )
        # no answer because a stage is down: 503 (retry later); every other answer is a 200
        stage_down = any(r.status == StageStatus.FAILED for r in result.stages)
        status = 503 if result.location is None and stage_down else 200
        return JSONResponse(body, status_code=status)

    @app.get("/metrics", include_in_schema=False)
    def prometheus_metrics():
        return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)

    @app.get(
        "/jobs/{job_id}",
        summary="status of a map-build job (vloc build --enqueue)",
        responses={403: {"model": ErrorOut}, 404: {"model": ErrorOut}, 503: {"model": ErrorOut}},
    )
    def job_status(request: Request, job_id: str):
        if jobs is None:
            raise NotFound("this gateway has no build queue (it runs without Redis: set VLOC_REDIS_URL)")
        job = jobs.get(job_id)
        spec = job.get("spec") if isinstance(job.get("spec"), dict) else {}
        name = spec.get("name") if isinstance(spec.get("name"), str) else None
        key = request_key(request)
        # a key sees the jobs of the maps it may query, as /localize does; a job whose map is
        # unknown (a legacy spec) only a key for every map
        if key is not None and not key.allows(name):
            auth.authorize(key, name or "?")
        return without_server_paths(job)

    install_cors(app, settings)  # last: the outermost middleware, so errors carry CORS headers too
    return app


def without_server_paths(job: dict) -> dict:
    """A job as REST shows it: the dataset, image root and scene by their file names, not the
    build machine's absolute paths (a client learns nothing of the server's layout from them;
    `vloc jobs` on the machine shows the paths), its error without its operator's detail (and
    without paths: one recorded by an older worker, or RQ's last traceback line, may hold some)."""
    job = {k: v for k, v in job.items() if k != "error_detail"}
    if isinstance(job.get("error"), str):
        job["error"] = without_paths(job["error"])
    spec = job.get("spec")
    if not isinstance(spec, dict):
        return job
    spec = {k: Path(v).name if k in ("source", "image_root") and isinstance(v, str) else v for k, v in spec.items()}
    options = spec.get("options")
    if isinstance(options, dict) and isinstance(options.get("scene"), str):
        spec["options"] = {**options, "scene": Path(options["scene"]).name}
    return {**job, "spec": spec}


def _doc(field: str) -> str:
    """A query parameter's description: the options model's, which owns it."""
    return LocalizeOptions.model_fields[field].description or ""


def parse_options(options_json: str | None, query: dict, prior: tuple, default_budget_ms: int) -> LocalizeOptions:
    """The request's options: its query parameters, then its JSON part's fields over them (each
    set is validated on its own, so a bad query parameter is refused even beside a JSON part);
    unset fields take the model's defaults, the budget the server's."""
    if any(v is not None for v in prior) and not all(v is not None for v in prior):
        raise InvalidOption("a prior needs all of prior_lat, prior_lon and prior_radius_m")
    fields = {k: v for k, v in query.items() if v is not None}
    fields.setdefault("budget_ms", default_budget_ms)
    if prior[0] is not None:
        fields["prior"] = dict(zip(("lat", "lon", "radius_m"), prior))
    opts = LocalizeOptions.validate_fields(fields)
    if options_json:
        part = LocalizeOptions.from_json(options_json)
        opts = opts.model_copy(update={name: getattr(part, name) for name in part.model_fields_set})
    return opts


def validated(body: dict) -> dict:
    """The response body checked against the declared schema (``LocalizeOut``) before it is sent:
    the handler returns a ``JSONResponse`` (for its 503 and cache headers), which FastAPI would
    not validate. A mismatch is a server bug and fails loudly here, never reaching a client.
    A NaN or infinity becomes null (logged as an error); one in a field that must be a number
    fails validation."""
    return LocalizeOut.model_validate(finite_or_null(body)).model_dump(mode="json", exclude_unset=True)


def to_response(result: LocalizeResult) -> dict:
    base = f"/maps/{result.map.name}/images"
    body = {
        "request_id": result.request_id,
        "status": result.status,
        "location": asdict(result.location) if result.location else None,
        "candidates": [
            {**asdict(c), "thumbnail": f"{base}/{c.image_id}/thumbnail?version={result.map.version}"}
            for c in result.candidates
        ],
        "stages": [asdict(s) for s in result.stages],
        "timings_ms": result.timings_ms,
        "map": {"name": result.map.name, "version": result.map.version},
        "images": {k: base64.b64encode(v).decode() for k, v in result.images.items()},
    }
    if result.pose:
        body["pose"] = result.pose
        # a GeoPose has no status: only a pose that is the answer's location is one. A pose in an
        # SfM model's own frame has no lat/lon; one MCLoc did not converge on, or whose accuracy
        # the map could not calibrate, leaves the previous stage's location standing, and its
        # radius is about that location, not about the pose (42 m from it on the demo's
        # wrong-street query)
        if result.location is not None and result.location.stage == Stage.REFINE:
            body["geopose"] = geopose(result)
    return body


def geopose(result: LocalizeResult) -> dict:
    pose, loc = result.pose, result.location
    w, x, y, z = pose["enu_quaternion_wxyz"]
    return {
        "id": result.request_id,
        "timestamp": int(time.time() * 1000),
        "type": "geopose",
        "accuracy": {"position": loc.accuracy_m, "orientation": pose["orientation_accuracy_deg"]},
        "geopose": {
            "position": {"lat": pose["lat"], "lon": pose["lon"], "h": pose["height"]},
            "quaternion": {"x": x, "y": y, "z": z, "w": w},
        },
    }
