"""Typed REST response schemas (they are also the OpenAPI documentation at ``/docs``). The
request's options are a contract of their own: :class:`services.contracts.options.LocalizeOptions`."""

from __future__ import annotations

import logging
import math
import typing

from fastapi import Request
from pydantic import BaseModel, ConfigDict, Field

from services.common.errors import InvalidOption
from services.contracts.stages import AnswerStatus, Stage, StageStatus

log = logging.getLogger("vloc.gateway")


class Out(BaseModel):
    """A response body part. JSON has no NaN or infinity: a non-finite number in a typed field
    fails validation, loudly, rather than reaching a client as invalid JSON."""

    model_config = ConfigDict(allow_inf_nan=False)


class UTMOut(Out):
    east: float
    north: float
    zone: int
    letter: str


class LocationOut(Out):
    lat: float
    lon: float
    height: float | None = Field(None, description="metres above the WGS84 ellipsoid (ellipsoidal); set when refined")
    utm: UTMOut
    accuracy_m: float = Field(description="radius within which the true position lies with probability `confidence`")
    confidence: float = Field(ge=0, le=1)
    stage: Stage = Field(description="the stage that produced this location")


class PoseOut(Out):
    """Camera axes x right, y down, z forward (the viewing direction); quaternions w x y z;
    ``quaternion_wxyz`` and ``enu_quaternion_wxyz`` are camera-to-world, ``world_to_camera``
    world-to-camera (COLMAP: x_cam = R(qvec) x_world + tvec)."""

    frame: str = Field(
        description="coordinate frame of position/quaternion: the map's scene frame (ENU metres), or an SfM "
        "model's own frame when it is not geo-registered (then no lat/lon)"
    )
    position: list[float] = Field(description="camera centre x y z in that frame (metres in the scene frame)")
    quaternion_wxyz: list[float] = Field(
        description="camera-to-world rotation in that frame, w x y z (camera axes x right, y down, z forward)"
    )
    world_to_camera: dict = Field(
        description="the inverse, COLMAP's convention: qvec (w x y z) and tvec, x_cam = R(qvec) x_world + tvec"
    )
    lat: float | None = None
    lon: float | None = None
    height: float | None = Field(None, description="metres above the WGS84 ellipsoid (ellipsoidal, GeoPose's h)")
    heading_deg: float | None = Field(None, description="compass heading of the view, from north at the camera")
    enu_quaternion_wxyz: list[float] | None = Field(
        None,
        description="camera-to-ENU rotation, w x y z, in east-north-up at the camera (GeoPose's frame); "
        "quaternion_wxyz is in the scene frame, ENU at the map's anchor, 0.009 deg apart per km",
    )
    score: float = Field(
        description="by method: mcloc and pnp+mcloc, the mean feature distance between the query and the render "
        "at the pose (lower is better; comparable within one map's schedule); pnp, the inliers' mean reprojection "
        "error in pixels"
    )
    steps: int = Field(description="by method: mcloc and pnp+mcloc, the MCLoc steps run; pnp, 1 (one solve)")
    status: str = Field(description="ok (converged), timeout (budget spent first), low_confidence")
    orientation_accuracy_deg: float | None = None
    method: str = Field(description="the refine method that produced the pose: mcloc, pnp or pnp+mcloc")


class CandidateOut(Out):
    image_id: int
    path: str
    lat: float
    lon: float
    score: float = Field(description="cosine similarity of the global descriptors")
    inliers: int | None = Field(None, description="geometrically verified inliers (re-rank stage)")
    distance_to_prior_m: float | None = None
    thumbnail: str = Field(description="URL of the database image's thumbnail")


class StageOut(Out):
    stage: Stage
    status: StageStatus
    confidence: float
    ms: float
    reason: str = ""
    detail: dict = Field(default_factory=dict)


class MapOut(Out):
    name: str
    version: str


class GeoPoseOut(Out):
    """The OSCP GeoPose response shape, which AR clients speak."""

    id: str
    timestamp: int = Field(description="milliseconds since the epoch")
    type: str = "geopose"
    accuracy: dict
    geopose: dict


class LocalizeOut(Out):
    request_id: str
    status: AnswerStatus
    location: LocationOut | None
    pose: PoseOut | None = None
    candidates: list[CandidateOut]
    stages: list[StageOut]
    timings_ms: dict[str, float]
    map: MapOut
    geopose: GeoPoseOut | None = None
    images: dict[str, str] = Field(default_factory=dict, description="base64 PNGs asked for (matches, render)")


class ErrorOut(Out):
    error: dict = Field(description="code (stable, machine-readable), message (what to do), detail")


# the query parameters of /localize that are LocalizeOptions fields under another name
PRIOR_PARAMETERS = {"prior_lat": "lat", "prior_lon": "lon", "prior_radius_m": "radius_m"}
ACCEPTED_IMAGE_TYPES = "image/jpeg, image/png, image/webp"


def describe_localize_inputs(openapi: dict, routes, path: str = "/localize") -> dict:
    """The OpenAPI document with ``POST /localize``'s inputs as the server accepts them.

    The handler reads the multipart ``options`` part as text (to answer a malformed one with its
    own message) and its query parameters as plain optionals; both are validated by
    :class:`LocalizeOptions`. Here the document says so: the ``options`` part is a JSON object
    with the LocalizeOptions schema (``encoding: application/json``), and each query parameter
    carries its LocalizeOptions field's type, bounds and enum. ``routes``: the app's, for the
    endpoints whose multipart bodies take no field they do not declare."""
    from services.contracts.options import LocalizeOptions, Prior

    ref = "#/components/schemas/{model}"
    components = openapi.setdefault("components", {}).setdefault("schemas", {})
    options_schema = LocalizeOptions.model_json_schema(ref_template=ref)
    components.update(options_schema.pop("$defs", {}))
    components["LocalizeOptions"] = options_schema
    prior_schema = Prior.model_json_schema(ref_template=ref)

    operation = openapi["paths"][path]["post"]
    for parameter in operation.get("parameters", []):
        name = parameter["name"]
        if name in PRIOR_PARAMETERS:
            field = dict(prior_schema["properties"][PRIOR_PARAMETERS[name]])
        elif name in options_schema["properties"]:
            field = dict(options_schema["properties"][name])
        else:
            continue
        # a query parameter is absent or a value: never null; the budget's default is the server's
        field = next((s for s in field.pop("anyOf", []) if s.get("type") != "null"), None) or field
        if name == "budget_ms":
            field.pop("default", None)
        field.pop("title", None)
        parameter["schema"] = {**field, "description": parameter.get("description", "")}

    media = operation["requestBody"]["content"]["multipart/form-data"]
    body_name = media["schema"]["$ref"].rsplit("/", 1)[-1]
    body = components[body_name]
    description = body["properties"]["options"].get("description", "")
    body["properties"]["options"] = {"$ref": "#/components/schemas/LocalizeOptions", "description": description}
    media["encoding"] = {"options": {"contentType": "application/json"}, "image": {"contentType": ACCEPTED_IMAGE_TYPES}}
    # the form fields of an endpoint that refuses undeclared inputs are all it takes
    for route in routes:
        if not refuses_undeclared_inputs(route):
            continue
        for method in route.methods:
            body = openapi["paths"].get(route.path_format, {}).get(method.lower(), {}).get("requestBody", {})
            form = body.get("content", {}).get("multipart/form-data", {})
            if "$ref" in form.get("schema", {}):
                components[form["schema"]["$ref"].rsplit("/", 1)[-1]]["additionalProperties"] = False
    return openapi


def refuses_undeclared_inputs(route) -> bool:
    """Whether ``route`` (any Starlette route) has the :func:`refuse_undeclared_inputs`
    dependency: the one owner of which endpoints refuse, read by the OpenAPI document too."""
    dependant = getattr(route, "dependant", None)
    return dependant is not None and any(d.call is refuse_undeclared_inputs for d in dependant.dependencies)


def declared_form_fields(request: Request) -> list[str]:
    """The form fields the matched route declares (none for a route without a form body)."""
    route = request.scope.get("route")
    dependant = getattr(route, "dependant", None)
    return sorted(p.alias for p in dependant.body_params) if dependant is not None else []


async def refuse_undeclared_inputs(request: Request) -> None:
    """A dependency of the data endpoints: a query parameter or a form field that
    the route does not declare is refused (422), not ignored. FastAPI drops both silently, so
    ``?topk=5``, a form part named ``option`` or ``/localize/sequence?map=town`` would be
    answered with the defaults and the user would never learn that the option was not read. The
    route's own declaration is the list of what it takes. (The form is the one FastAPI has
    already parsed for the endpoint, read again from Starlette's cache.)"""
    dependant = request.scope["route"].dependant
    path = request.url.path
    query = {p.alias for p in dependant.query_params}
    unknown = sorted(set(request.query_params) - query)
    if unknown:
        said = _unknown("query parameter", unknown)
        if query:
            raise InvalidOption(f"{said}; {path} takes {', '.join(sorted(query))}")
        if dependant.body_params:
            raise InvalidOption(f"{said}; {path} takes its options in the form's 'options' part (a JSON object)")
        raise InvalidOption(f"{said}; {path} takes no query parameters")
    fields = declared_form_fields(request)
    if not fields:
        return
    form = await request.form()
    unknown = sorted(set(form.keys()) - set(fields))
    if unknown:
        raise InvalidOption(f"{_unknown('form field', unknown)}; {path} takes the form fields {', '.join(fields)}")
    # a field the route takes once, sent twice: FastAPI would read the last and drop the others
    single = {p.alias for p in dependant.body_params if typing.get_origin(p.field_info.annotation) is not list}
    repeated = sorted(name for name in single if len(form.getlist(name)) > 1)
    if repeated:
        hint = " (several frames go to /localize/sequence, as 'images')" if "image" in repeated else ""
        raise InvalidOption(
            f"form field {', '.join(map(repr, repeated))} sent {len(form.getlist(repeated[0]))} times; "
            f"{path} takes one{hint}"
        )


def _unknown(kind: str, names: list[str]) -> str:
    return f"unknown {kind}{'s' if len(names) > 1 else ''} {', '.join(map(repr, names))}"


def finite_or_null(value, path: str = "body", bad: list[str] | None = None):
    """``value`` (a response body) with every NaN or infinity replaced by ``None``; each one is
    logged as an error naming where it was (a stage produced it: a bug to find, not an answer to
    send). JSON has no NaN: ``json.dumps`` would write ``NaN``, which strict parsers refuse."""
    top = bad is None
    bad = [] if top else bad
    if isinstance(value, float) and not math.isfinite(value):
        bad.append(f"{path}={value}")
        value = None
    elif isinstance(value, dict):
        value = {k: finite_or_null(v, f"{path}.{k}", bad) for k, v in value.items()}
    elif isinstance(value, list | tuple):
        value = [finite_or_null(v, f"{path}[{i}]", bad) for i, v in enumerate(value)]
    if top and bad:
        log.error("non-finite numbers in a response, sent as null: %s", ", ".join(bad))
    return value
