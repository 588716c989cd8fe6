"""The refine stage's algorithm side, per map version: the scene model, MCLoc from the best
verified candidate's pose (or a pose the request gives), and the answer geo-referenced.

Rendering runs on one dedicated thread: the GL context is created there and used only there,
whichever request thread asks.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import numpy as np

from services.common.errors import InvalidOption
from services.common.geometry import Camera, Pose, rotation_angle_deg
from services.common.georegistration import GeoRegistration
from services.common.images import encode_png
from services.common.mapstore import MapArtifact
from services.common.registry import MapRegistry, VersionCache
from services.contracts.stages import REQUEST_INIT, IntrinsicsSource, MapRef, PoseFrame, PoseOutput, RefineMethod, Stage
from services.pose.mcloc import check_preset_runs_here, get_preset, prepare_features, refine
from services.pose.render import Scene, load_scene
from services.pose.sfm_map import SfmLocalizer, pnp_intrinsics, query_camera

log = logging.getLogger("vloc.pose")

RENDER_PNG_SIDE = 1024
# a PnP pose starts MCLoc close (Sacre-Coeur leave-one-out: within 3.7 % of the scene distance
# and 1.5 deg, docs/sfm.md): the schedule without its coarse stage
PNP_MCLOC_PRESET = "cpu-near"


def camera_for_query(rgb: np.ndarray, intrinsics: dict | None, database_camera: dict | None) -> tuple[Camera, str]:
    """The query's intrinsics: the cascade's (the request's or the photo's EXIF, its
    ``source`` says which), or else the database camera's scaled to the query's size (an
    assumption the response states)."""
    height, width = rgb.shape[:2]
    if intrinsics:
        return query_camera(intrinsics, width, height)
    if database_camera:
        try:
            return query_camera(database_camera, width, height)[0], IntrinsicsSource.DATABASE_CAMERA.value
        except InvalidOption:
            raise InvalidOption(
                f"the request gave no intrinsics and the map's database camera "
                f"({database_camera['width']}x{database_camera['height']}) is not this {width}x{height} "
                "photo's (another aspect ratio): pass `intrinsics`"
            ) from None
    raise InvalidOption("refinement needs the query's intrinsics: pass `intrinsics` (COLMAP model and params)")


class MapScene:
    def __init__(self, artifact: MapArtifact):
        section = artifact.manifest.scene
        self.artifact = artifact
        self.section = section
        self.scene: Scene = load_scene(artifact.path(section.file), up=section.up)
        geo = section.geo
        self.geo = GeoRegistration.from_dict(geo)
        self.geo.warn_if_legacy(artifact.manifest.name)
        # a map whose schedule this machine cannot run (bf16 stages on a CPU without bf16) still
        # loads: PnP and its MCLoc (cpu-near) serve it, and MCLoc with the map's schedule says why not
        self.preset_unavailable = ""
        try:
            preset = check_preset_runs_here(section.refine.preset)
        except InvalidOption as exc:
            self.preset_unavailable = (
                f"this map's refine schedule {section.refine.preset!r} cannot run here: {exc.message}"
            )
            log.warning("map %s: %s", artifact.manifest.name, self.preset_unavailable)
            return
        # the feature graphs for the database cameras' shapes now, not in the first query's budget
        shapes = {(c["model"], c["width"], c["height"], tuple(c["params"])) for c in artifact.images.cameras if c}
        for model, width, height, params in shapes:
            prepare_features(preset, Camera(model, width, height, list(params)))
        calibration = artifact.manifest.calibration.get(Stage.REFINE) or {}
        if "accuracy" in calibration and calibration.get("schedule") != preset.schedule_key:
            log.warning(
                "map %s: its refine calibration was fit on another MCLoc schedule than this vloc's %r "
                "(built by an older version?): MCLoc answers will state the previous stage's radius "
                "plus the distance moved instead; rebuild the map to calibrate them",
                artifact.manifest.name,
                section.refine.preset,
            )

    def picture(self, camera: Camera, pose: Pose) -> bytes:
        """The scene seen from ``pose`` as a PNG, at most RENDER_PNG_SIDE pixels long: the query's
        own size (up to the upload limit's 40 MP) would make the renderer allocate, and the
        answer carry, that much."""
        preview = camera.scaled_to(min(RENDER_PNG_SIDE, max(camera.width, camera.height)))
        return encode_png(self.scene.render(preview, [pose]).color[0])

    def refine(
        self,
        rgb: np.ndarray,
        init_image_id: int | None,
        init_pose: tuple | None,
        intrinsics: dict | None,
        budget_s: float,
        want_png: bool,
        preset: str | None = None,
        init_origin: str = REQUEST_INIT,
        cancelled: threading.Event | None = None,
    ) -> PoseOutput:
        """``preset``: the MCLoc schedule, default the map's; ``init_origin``: what ``init_pose``
        is (the request's, or PnP's pose); ``cancelled``: set when the caller has gone (MCLoc
        stops before its next step)."""
        if preset is None and self.preset_unavailable:
            raise InvalidOption(self.preset_unavailable)
        table = self.artifact.images
        if init_pose is not None:
            start, origin = Pose(tuple(init_pose[:4]), tuple(init_pose[4:])), init_origin
        elif init_image_id is not None and table.has_pose(init_image_id):
            start = Pose(tuple(table.qvec[init_image_id]), tuple(table.tvec[init_image_id]))
            origin = f"database image {init_image_id}"
        else:
            raise InvalidOption("no initial pose: the best candidate has no pose and the request gave none")
        camera, intrinsics_source = camera_for_query(
            rgb, intrinsics, table.cameras[init_image_id] if init_image_id is not None else None
        )
        settings = self.section.refine
        schedule = get_preset(preset or settings.preset)
        result = refine(
            rgb,
            camera,
            start,
            self.scene,
            preset=schedule,
            seed=0,
            budget_s=budget_s,
            scale=settings.scale,
            cancelled=cancelled,
        )
        pose = result.pose
        png = self.picture(camera, pose) if want_png else None
        improvement = 1.0 - result.score / result.initial_score if result.initial_score > 0 else 0.0
        geo = self.geo.pose_to_geo(pose)
        return PoseOutput(
            qvec=tuple(float(v) for v in pose.qvec),
            tvec=tuple(float(v) for v in pose.tvec),
            score=float(result.score),
            steps=result.steps,
            status=result.status,
            confidence=float(np.clip(improvement, 0.0, 1.0)),
            detail={
                "method": RefineMethod.MCLOC.value,
                "preset": schedule.name,
                "schedule": schedule.schedule_key,
                "init": origin,
                "intrinsics_source": intrinsics_source,
                "renders": result.renders,
                "initial_score": float(result.initial_score),
                "converged": result.converged,
                "message": result.message,
                "elapsed_s": round(result.elapsed_s, 3),
                "geo": geo,
                "moved_m": float(np.linalg.norm(pose.center - start.center)),
                "turned_deg": float(rotation_angle_deg(pose.R, start.R)),
            },
            render_png=png,
        )


class MapPose:
    """What one map version refines with: MCLoc over its dense scene model, PnP over its SfM
    model, or both (PnP first, MCLoc from the PnP pose, the better-scoring pose answers; MCLoc
    is not run where PnP's calibrated radius is already finer than MCLoc resolves)."""

    def __init__(self, artifact: MapArtifact):
        manifest = artifact.manifest
        self.scene = MapScene(artifact) if manifest.scene else None
        self.sfm = SfmLocalizer(artifact) if manifest.sfm else None
        # what MCLoc from a PnP pose can still improve on, at this map's scale
        scale = manifest.scene.refine.scale if manifest.scene else 1.0
        self.mcloc_resolves_m = get_preset(PNP_MCLOC_PRESET).stages[-1].still_within_m(scale)

    def refine(
        self, rgb, init_image_id, init_pose, intrinsics, budget_s, want_png, candidate_ids, cancelled=None
    ) -> PoseOutput:
        if self.sfm is None or not candidate_ids:
            if self.scene is None:
                raise InvalidOption("this map's SfM model localizes from retrieved candidates: the request gave none")
            return self.scene.refine(rgb, init_image_id, init_pose, intrinsics, budget_s, want_png, cancelled=cancelled)
        started = time.perf_counter()
        # PnP first even when the request gave an initial pose (an AR app's tracking): its pose
        # does not depend on one, and its radius is calibrated where MCLoc from the request's
        # pose can state only the previous radius plus the distance it moved
        pnp, pose = self.sfm.localize(rgb, candidate_ids, intrinsics)
        if pose is None and init_pose is not None and self.scene is not None:
            try:
                mcloc = self.scene.refine(
                    rgb,
                    init_image_id,
                    init_pose,
                    intrinsics,
                    max(budget_s - (time.perf_counter() - started), 0.0),
                    want_png,
                    cancelled=cancelled,
                )
            except InvalidOption as exc:  # (this CPU cannot run the map's schedule, say): PnP's refusal stands
                pnp.detail["message"] += f"; MCLoc from the request's pose cannot run: {exc.message}"
                return pnp
            mcloc.detail.update(pnp_refused=dict(pnp.detail))
            return mcloc
        if pose is None or self.scene is None or pnp.detail["frame"] != PoseFrame.ENU:
            return pnp  # (an unregistered SfM model's frame is not the scene's)
        # PnP's camera, and so its source: MCLoc's answer says where its intrinsics came from
        pnp_camera = pnp_intrinsics(pnp.detail, rgb.shape[1], rgb.shape[0])

        def pnp_answers(mcloc: dict) -> PoseOutput:
            """PnP's pose answers, with what MCLoc did (its scores, or why it did not run) and the
            picture of PnP's pose, not of one MCLoc ended on."""
            pnp.detail.update(mcloc=mcloc)
            if want_png:
                pnp.render_png = self.scene.picture(camera_for_query(rgb, pnp_camera, None)[0], pose)
            return pnp

        radius = pnp.detail.get("accuracy_m")
        if radius is not None and radius < self.mcloc_resolves_m:
            # MCLoc's last stage counts moves this small as standing still: on the demo town it
            # never bettered such a pose (docs/sfm.md), and it would cost about a second
            return pnp_answers(
                {
                    "skipped": f"PnP's calibrated radius ({radius:.3f} m) is finer than MCLoc "
                    f"resolves ({self.mcloc_resolves_m:.3f} m)"
                }
            )
        mcloc = self.scene.refine(
            rgb,
            init_image_id,
            tuple(pose.qvec) + tuple(pose.tvec),
            pnp_camera,
            max(budget_s - (time.perf_counter() - started), 0.0),
            want_png,
            preset=PNP_MCLOC_PRESET,
            init_origin="PnP pose",
            cancelled=cancelled,
        )
        # MCLoc scored the PnP pose as its start, at the level and resolution of its answer: keep
        # MCLoc's pose only where it scores better (a search that found nothing better ends on
        # PnP's pose, and the answer is PnP's)
        if not (math.isfinite(mcloc.score) and mcloc.score < mcloc.detail["initial_score"]):
            return pnp_answers({"score": mcloc.score, "initial_score": mcloc.detail["initial_score"]})
        mcloc.detail.update(method=RefineMethod.PNP_MCLOC.value, pnp=pnp.detail, frame=PoseFrame.ENU.value)
        return mcloc


class PoseService:
    """The refine stage in-process (:class:`services.contracts.stages.PoseStage`); the
    refinement itself keeps to ``budget_s``, and stops early once ``cancelled`` is set."""

    def __init__(self, registry: MapRegistry):
        self.registry = registry
        # refinements run on their callers' threads, side by side: every GL call makes the
        # context current for its own thread (services/pose/render.py gl_current) and every
        # feature batch has its own inference request, so nothing here needs one thread (a
        # single refine thread had queued the PnP and MCLoc of concurrent queries; docs/speed.md)
        self._scenes = VersionCache(lambda name, version: MapPose(registry.get(name, version)), keep=2)

    def refine(
        self,
        map_ref: MapRef,
        rgb: np.ndarray,
        init_image_id: int | None,
        init_pose: tuple | None,
        intrinsics: dict | None,
        budget_s: float,
        want_png: bool = False,
        timeout_s: float | None = None,
        candidate_ids: list[int] | None = None,
        cancelled: threading.Event | None = None,
    ) -> PoseOutput:
        if not math.isfinite(budget_s) or budget_s <= 0:
            raise InvalidOption("no time left in the budget for refinement")

        return self._scenes.get(map_ref.name, map_ref.version).refine(
            rgb, init_image_id, init_pose, intrinsics, budget_s, want_png, candidate_ids, cancelled
        )
