"""The PnP refine method over a map's structure-from-motion model: the query localized against
the top candidates' 3D points, the pose moved into the map's ENU frame when the model is
geo-registered, and its accuracy from the pose's own uncertainty scaled by the map's held-out
calibration."""

from __future__ import annotations

import math

import numpy as np

from services.common.errors import MapFormatError
from services.common.geometry import Camera, Pose
from services.common.georegistration import GeoRegistration, Similarity
from services.common.manifest import SfmSection
from services.common.mapstore import MapArtifact
from services.contracts.stages import IntrinsicsSource, PoseFrame, PoseOutput, RefineMethod
from services.pose.pnp import ACCURACY_LEVEL, DATABASE_CAMERA_CALIBRATION, SIGMA_WITH_FOCAL, PnPResult, SfmFeatures
from services.pose.sfm_features import localize_photo, map_sfm_features


def query_camera(intrinsics: dict, width: int, height: int) -> tuple[Camera, str]:
    """A refine request's ``intrinsics`` (COLMAP ``model``, ``width``, ``height``, ``params``;
    ``source``, default the request) as the camera of a ``width x height`` query, and its source."""
    camera = Camera.from_dict(intrinsics)
    camera.check_describes(width, height)
    if (camera.width, camera.height) != (width, height):
        camera = camera.resized(width, height)
    return camera, intrinsics.get("source", IntrinsicsSource.REQUEST.value)


def pnp_intrinsics(detail: dict, width: int, height: int) -> dict:
    """The camera a PnP answer used (its ``detail``'s: the request's, the photo's EXIF or the one
    RANSAC estimated, at the query's size) as the intrinsics of a refine request for that
    ``width x height`` query, saying where they came from."""
    camera = detail["camera"]
    return {
        "model": camera["model"],
        "width": width,
        "height": height,
        "params": camera["params"],
        "source": detail["intrinsics_source"],
    }


GIVEN = "given"  # the calibration of poses made with the intrinsics a request or the photo's EXIF gave


def calibration_way(result: PnPResult) -> str:
    """Which of the map's PnP calibrations scales this pose: the way PnP made it without
    intrinsics (its focal length estimated, or the database's), else :data:`GIVEN` (a request's
    or the photo's EXIF intrinsics: ``with_intrinsics``)."""
    made = (IntrinsicsSource.ESTIMATED, IntrinsicsSource.DATABASE_CAMERA)
    return result.intrinsics if result.intrinsics in made else GIVEN


def uncalibrated_reason(position: dict) -> str:
    """Why a map states no PnP accuracy, from its calibration's ``position`` block (``n`` held-out
    images localized, ``needs`` for a radius at its coverage; maps built before either: the gist)."""
    if "needs" not in position:
        return "the map's build could not calibrate PnP's accuracy on its held-out images"
    return (
        f"the map's build localized {position.get('n', 0)} of its held-out images and a radius at "
        f"{position.get('coverage', ACCURACY_LEVEL):.0%} coverage needs at least {position['needs']}: "
        "build it with more images to calibrate PnP's accuracy"
    )


def sigma_support(held_out: list[dict]) -> float | None:
    """The largest predicted position sigma (model units) among the held-out images a factor was
    fit on, as the map stores them (``sfm.localization.accuracy.held_out``): a pose less certain
    than all of them is outside what the factor was shown to cover. The build judges its wrong
    candidates by this value too, so both apply one rule to one number."""
    return max((h["sigma"] for h in held_out if "sigma" in h), default=None)


class SfmLocalizer:
    def __init__(self, artifact: MapArtifact):
        section: SfmSection = artifact.manifest.sfm
        self.section = section
        # the query is extracted and matched as the map's SfM features were (SIFT or XFeat)
        self.kind = map_sfm_features(section.features, section.feature_config)
        self.features = SfmFeatures.load(artifact.path(SfmSection.FEATURES_FILE))
        if self.features.image_sizes is None and self.kind.name != "sift":
            raise MapFormatError(
                f"the map's {SfmSection.FEATURES_FILE} has no image sizes, which {self.kind.name} needs"
            )
        self.similarity = Similarity.from_dict(section.georegistration["similarity"]) if section.registered else None
        self.geo = GeoRegistration.from_dict(section.geo) if section.geo else None
        if self.geo:
            self.geo.warn_if_legacy(artifact.manifest.name)
        self.top_k = int(section.localization.get("top_k", 5))
        self.min_inliers = int(section.localization.get("min_inliers", 15))
        accuracy = section.localization.get("accuracy", {})
        # the sigma its factor and support were calibrated on (a map built before the focal was in it: without)
        self.focal_in_sigma = accuracy.get("sigma") == SIGMA_WITH_FOCAL
        # held-out images localized as a query without intrinsics (each way: the focal length
        # estimated, the database's), and (posed databases) with their own: a pose is scaled by
        # the factor of the way it was made (a map built before the database's way: never made)
        given = accuracy.get("with_intrinsics", accuracy)
        by_way = {
            GIVEN: given,
            IntrinsicsSource.ESTIMATED: accuracy,
            IntrinsicsSource.DATABASE_CAMERA: accuracy.get(DATABASE_CAMERA_CALIBRATION, accuracy),
        }
        self.factors = {
            way: (calibration.get("position", {}).get("factor"), calibration.get("orientation", {}).get("factor"))
            for way, calibration in by_way.items()
        }
        # why a factor is missing, for the answer that cannot state an accuracy without it
        self.uncalibrated_reason = {
            way: uncalibrated_reason(calibration.get("position", {})) for way, calibration in by_way.items()
        }
        # the share of held-out errors the position factor covers: the probability its accuracy
        # holds for a pose from right candidates (maps built before it was written: the level used)
        self.coverage = {
            way: float(calibration.get("position", {}).get("coverage", ACCURACY_LEVEL))
            for way, calibration in by_way.items()
        }
        # the largest predicted sigma (model units) among the held-out images a factor was fit on:
        # a pose less certain than all of them is outside what the factor was shown to cover (on
        # the demo town, a pose from another street's candidates: 0.76 m against at most 0.10 m)
        self.sigma_support = {
            way: sigma_support(calibration.get("held_out", [])) for way, calibration in by_way.items()
        }
        # how often PnP accepted held-out database images' poses from their right candidates and
        # (maps built since it was measured) from wrong ones, farther than the retrieval radius:
        # what PnP accepting or refusing a pose says about its candidates
        self.acceptance = {way: _acceptance(calibration) for way, calibration in by_way.items()}

    def estimate(
        self, rgb: np.ndarray, candidate_ids: list[int], intrinsics: dict | None, earlier: dict | None = None
    ) -> tuple[PnPResult, dict]:
        """The PnP estimate in the model frame (inliers included) against the first
        :attr:`top_k` candidates the model registered, and what the answer reports of the query
        side: its keypoint count and the candidates matched (the extraction's time is in the
        result's ``seconds``), with the query's ``extracted`` features for another try
        (``earlier``: that try's query side, whose features this one reuses)."""
        height, width = rgb.shape[:2]
        camera, source = query_camera(intrinsics, width, height) if intrinsics else (None, "")
        candidates = [i for i in candidate_ids if self.features.has_image(i)][: self.top_k]
        result, query = localize_photo(
            self.kind,
            rgb,
            camera,
            source,
            candidates,
            self.features,
            self.min_inliers,
            extracted=earlier["extracted"] if earlier else None,
            focal_in_sigma=self.focal_in_sigma,
        )
        extracted = (query, result.seconds[self.kind.name])
        return result, {"keypoints": len(query.keypoints), "candidates": candidates, "extracted": extracted}

    def _check_support(self, result: PnPResult) -> None:
        """Refuse the estimate (set its ``reason``) when its predicted sigma is beyond every
        held-out database image's, the support its accuracy factor was calibrated on."""
        way = calibration_way(result)
        support, calibrated = self.sigma_support[way], self.factors[way][0] is not None
        if result.trusted and calibrated and support is not None and not result.position_sigma <= support:
            result.reason = (
                f"the pose's predicted position sigma {result.position_sigma:.3g} is above every held-out "
                f"database image's (at most {support:.3g}, model units): outside what its accuracy was calibrated on"
            )

    def localize(
        self, rgb: np.ndarray, candidate_ids: list[int], intrinsics: dict | None
    ) -> tuple[PoseOutput, Pose | None]:
        """The PnP answer, and its pose in the map frame (ENU when registered) when trusted."""
        result, query = self.estimate(rgb, candidate_ids, intrinsics)
        self._check_support(result)
        exif_refused = None
        if not result.trusted and intrinsics and intrinsics.get("source") == IntrinsicsSource.EXIF:
            # a photo's EXIF focal length can be wrong (digital zoom, a crop or an edit keeping the
            # tags): the same photo without it got its centimetre pose, the focal length estimated
            # with the pose. (Two tries let a wrong candidate through a little more often than the
            # one the map's acceptance rates measured.)
            exif_refused = f"with the EXIF focal length {intrinsics['params'][0]:.0f} px: {result.reason or 'no pose'}"
            result, query = self.estimate(rgb, candidate_ids, None, earlier=query)
            self._check_support(result)
        way = calibration_way(result)  # the calibration this pose is scaled by
        detail = {
            "method": RefineMethod.PNP.value,
            "frame": (PoseFrame.ENU if self.similarity else PoseFrame.MODEL).value,
            "intrinsics_source": result.intrinsics,
            "camera": {"model": result.camera.model, "params": list(result.camera.params)},
            "keypoints": query["keypoints"],
            "candidates": query["candidates"],
            "matches_per_image": {str(k): v for k, v in result.per_image.items()},
            "correspondences": result.correspondences,
            "inliers": result.inliers,
            "reprojection_error_px": _finite(result.reprojection_error_px),
            "seconds": {k: round(v, 4) for k, v in result.seconds.items()},
        }
        if not self.similarity:
            detail["frame_note"] = f"the SfM model is not geo-registered ({self.section.georegistration.get('reason')})"
        detail["acceptance"] = self.acceptance[way]
        if exif_refused:
            detail["exif_refused"] = exif_refused
        if result.other_intrinsics:
            detail["other_intrinsics"] = result.other_intrinsics
        if not result.trusted:
            detail["message"] = result.reason or "no pose"
            if exif_refused:
                detail["message"] += f"; {exif_refused}"
            elif result.intrinsics == IntrinsicsSource.REQUEST:
                detail["message"] += " (with the request's intrinsics: if they are not this photo's, send none)"
            return PoseOutput((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), math.nan, 0, "low_confidence", 0.0, detail), None
        pose = self.similarity.transform_pose(result.pose) if self.similarity else result.pose
        units = self.similarity.scale if self.similarity else 1.0
        position_factor, orientation_factor = self.factors[way]
        accuracy = position_factor * result.position_sigma * units if position_factor is not None else None
        orientation = orientation_factor * result.orientation_sigma_deg if orientation_factor is not None else None
        # metres in a geo-registered model; an unregistered one has only its own units
        position_key = "accuracy_m" if self.similarity else "accuracy_model_units"
        detail.update(
            {
                "position_sigma": _finite(result.position_sigma * units),
                "orientation_sigma_deg": _finite(result.orientation_sigma_deg),
                position_key: _finite(accuracy),
                "accuracy_coverage": self.coverage[way],
                "orientation_accuracy_deg": _finite(orientation),
            }
        )
        if accuracy is None:
            detail["accuracy_note"] = self.uncalibrated_reason[way]
        if self.geo and self.similarity:
            detail["geo"] = self.geo.pose_to_geo(pose)
        out = PoseOutput(
            tuple(float(v) for v in pose.qvec),
            tuple(float(v) for v in pose.tvec),
            float(result.reprojection_error_px),
            1,
            "ok",
            result.inliers / result.correspondences,  # the share of correspondences the pose explains
            detail,
        )
        return out, pose


def _acceptance(calibration: dict) -> dict:
    """How many poses PnP accepted ``of`` those it tried, from right candidates (the held-out
    images with a pose) and from wrong ones (None where the map did not measure it)."""
    held_out, wrong = calibration.get("held_out", []), calibration.get("wrong_candidates")
    return {
        "right": {"accepted": sum(1 for h in held_out if "reason" not in h), "of": len(held_out)},
        "wrong": {"accepted": wrong["accepted"], "of": wrong["of"]} if wrong and wrong["of"] else None,
    }


def _finite(value):
    return float(value) if value is not None and math.isfinite(value) else None
