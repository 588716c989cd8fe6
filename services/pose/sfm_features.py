"""The local features an SfM map is built from and PnP matches a query with: SIFT as COLMAP
computes it (the default), or XFeat, the re-rank stage's extractor and matcher (mutual nearest
neighbours or LighterGlue) with its preprocessing, imported into the reconstruction the way hloc
imports its own features. The names are the map format's (``services.common.manifest.SFM_FEATURES``:
what ``vloc build --sfm-features`` offers and ``sfm.features`` records); :func:`sfm_features`
makes each.

Keypoints are in the original image's pixels with COLMAP's convention (pixel centres at +0.5),
so the build writes them into COLMAP's database as they are and a query's lift onto the same
cameras; descriptors come in the dtype the map stores (:attr:`storage`).
"""

from __future__ import annotations

import time

import numpy as np

from services.common.errors import InvalidOption, MapFormatError
from services.common.geometry import Camera
from services.common.manifest import SFM_FEATURES
from services.common.threads import PerThread
from services.pose.pnp import (
    MIN_INLIERS,
    ImageFeatures,
    PnPResult,
    SfmFeatures,
    extract_sift,
    localize,
    match_sift,
    sift_extractor,
)
from services.pose.sift_workers import shared_workers
from services.rerank.config import FeatureConfig, get_preset
from services.rerank.features import LocalFeatures, make_extractor
from services.rerank.matching import make_matcher

# the XFeat configuration of a map whose re-ranking is not XFeat (XFeat's own matcher)
DEFAULT_XFEAT_PRESET = "xfeat-mnn"


class SiftSfmFeatures:
    """pycolmap's SIFT (long side <= ``services.pose.pnp.SIFT_MAX_SIDE``), matched by mutual nearest
    neighbours with Lowe's ratio. COLMAP's extractor is not safe to share between threads: each
    thread that extracts gets its own. ``in_workers``: extract in worker processes instead
    (:mod:`services.pose.sift_workers`: a server's, whose other threads must not wait on the GIL
    COLMAP holds while it extracts)."""

    name = "sift"
    storage = np.uint8
    descriptor_dim = 128

    def __init__(self, in_workers: bool = False):
        self._workers = shared_workers() if in_workers else None
        self._extractors = PerThread(sift_extractor)

    def config(self) -> dict | None:
        return None  # nothing to record: SIFT's settings are the code's

    def extract(self, rgb: np.ndarray) -> ImageFeatures:
        if self._workers is not None:
            keypoints, descriptors = self._workers.extract(rgb)
        else:
            keypoints, descriptors = extract_sift(rgb, self._extractors.get())
        return ImageFeatures(keypoints, descriptors, (rgb.shape[1], rgb.shape[0]))

    def match(self, query: ImageFeatures, database: ImageFeatures) -> np.ndarray:
        return match_sift(query, database)


class XFeatSfmFeatures:
    """The re-rank stage's XFeat extractor (its downscaling, keypoint budget and float16
    precision) and matcher (``config.matcher``), keypoints taken back to the original pixels."""

    name = "xfeat"
    storage = np.float16  # unit-norm floats, as the re-rank stage's feature store keeps them
    descriptor_dim = 64

    def __init__(self, config: FeatureConfig):
        if config.extractor != "xfeat":
            raise InvalidOption(f"XFeat SfM features need an XFeat configuration, not {config.extractor!r}")
        self.feature_config = config
        self._extract = make_extractor(config)
        self._match = make_matcher(config)

    def config(self) -> dict:
        return self.feature_config.to_dict()

    def extract(self, rgb: np.ndarray) -> ImageFeatures:
        features = self._extract(rgb)
        # XFeat's keypoints are pixel indices of the working image: centre at +0.5, then scaled
        keypoints = (features.keypoints.astype(np.float64) + 0.5) * features.scale_to_original()
        return ImageFeatures(keypoints, features.descriptors, features.original_size)

    def match(self, query: ImageFeatures, database: ImageFeatures) -> np.ndarray:
        # the matchers read keypoints only relative to their image's size (LighterGlue normalises
        # them by it), so the original frame serves as well as the working one
        return self._match(_as_local(query), _as_local(database))


def _as_local(features: ImageFeatures) -> LocalFeatures:
    return LocalFeatures(
        keypoints=np.asarray(features.keypoints, dtype=np.float32),
        descriptors=np.asarray(features.descriptors, dtype=np.float32),
        scores=np.zeros(len(features.keypoints), dtype=np.float32),
        image_size=tuple(features.size),
        original_size=tuple(features.size),
    )


SfmFeatureKind = SiftSfmFeatures | XFeatSfmFeatures


def localize_photo(
    kind: SfmFeatureKind,
    rgb: np.ndarray,
    camera: Camera | None,
    intrinsics_source: str,
    candidate_ids,
    features: SfmFeatures,
    min_inliers: int = MIN_INLIERS,
    extracted: tuple[ImageFeatures, float] | None = None,
    focal_in_sigma: bool = True,
) -> tuple[PnPResult, ImageFeatures]:
    """A photo's PnP pose against ``features`` (:func:`services.pose.pnp.localize`), from its
    ``kind`` features extracted and matched as the map's were; the result's ``seconds`` name the
    extraction by the features' name. Returns the query's features too. ``extracted``: this
    photo's features and their extraction's seconds from an earlier try (PnP again with other
    intrinsics), not extracted twice. ``focal_in_sigma``: as :func:`services.pose.pnp.localize`."""
    if extracted is None:
        t = time.perf_counter()
        extracted = kind.extract(rgb), time.perf_counter() - t
    query, extraction_s = extracted
    result = localize(
        query,
        camera,
        intrinsics_source,
        candidate_ids,
        features,
        min_inliers,
        match=kind.match,
        focal_in_sigma=focal_in_sigma,
    )
    result.seconds = {kind.name: extraction_s, **result.seconds}
    return result, query


def build_feature_config(name: str, rerank: FeatureConfig | None) -> FeatureConfig | None:
    """The configuration a build extracts and matches ``name`` features with: for XFeat, the
    map's re-ranking configuration when that is XFeat (so the SfM's and the re-ranking's
    features are the same), else :data:`DEFAULT_XFEAT_PRESET`; None for SIFT."""
    if name not in SFM_FEATURES:
        raise InvalidOption(f"unknown SfM features {name!r}; use {', '.join(SFM_FEATURES)}")
    if name == "sift":
        return None
    return rerank if rerank is not None and rerank.extractor == "xfeat" else get_preset(DEFAULT_XFEAT_PRESET)


def sfm_features(name: str, config: dict | FeatureConfig | None = None, serving: bool = False) -> SfmFeatureKind:
    """The features ``name`` (with the XFeat ``config`` the map recorded); ``serving``: for a
    server's queries (SIFT in worker processes)."""
    if name == "sift":
        return SiftSfmFeatures(in_workers=serving)
    if name == "xfeat":
        if config is None:
            raise InvalidOption("XFeat SfM features need their configuration")
        return XFeatSfmFeatures(config if isinstance(config, FeatureConfig) else FeatureConfig.from_dict(config))
    raise InvalidOption(f"unknown SfM features {name!r}; use {', '.join(SFM_FEATURES)}")


def map_sfm_features(name: str, config: dict | None) -> SfmFeatureKind:
    """The features a map's SfM model was built from, as a server extracts them, or a
    :class:`MapFormatError` that says why this code cannot match them (a map from a newer vloc,
    or a damaged manifest)."""
    if name not in SFM_FEATURES:
        raise MapFormatError(
            f"the map's SfM model is built from {name!r} features, which this vloc cannot match "
            f"(it knows {', '.join(SFM_FEATURES)}); rebuild the map with --sfm-features one of those"
        )
    try:
        return sfm_features(name, config, serving=True)
    except InvalidOption as exc:
        raise MapFormatError(f"the map's SfM feature configuration is not valid: {exc.message}") from None
