"""What a map's ``manifest.json`` says, section by section, with the names of the files each
section owns. One typed section per stage, so a reader writes ``manifest.dnc.default_top_n``,
not a string key, and a file name is written down once (``DnCSection.MODEL_FILE``).

Sections keep fields they do not know (``extra="allow"``): a map written by a newer vloc, or a
section's free-form report, loads unchanged. Format version 1 is today's layout; a change that
old readers cannot read bumps :data:`FORMAT_VERSION` and comes with a migration of the old one.
"""

from __future__ import annotations

from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field

FORMAT = "vloc-map"
FORMAT_VERSION = 1
IMAGES_FILE = "images.csv"
MANIFEST_FILE = "manifest.json"
THUMBNAILS_FILE = "thumbnails.bin"
THUMBNAIL_OFFSETS_FILE = "thumbnails.idx.npy"
DEFAULT_RADIUS_M = 25.0  # the place-recognition convention: a prediction within 25 m is right
# the local features an SfM model can be built from (SfmSection.features, `vloc build --sfm-features`);
# services/pose/sfm_features.py extracts and matches each
SFM_FEATURES = ("sift", "xfeat")
DEFAULT_SFM_FEATURES = "sift"


class Section(BaseModel):
    model_config = ConfigDict(extra="allow")


class StageAvailability(BaseModel):
    available: bool
    reason: str = ""


class ModelSection(Section):
    """The global descriptor model: a name in ``services.descriptor.models.MODELS`` and its config."""

    name: str
    config: dict[str, Any] = Field(default_factory=dict)
    weights: str | None = None
    weights_sha256: str | None = None


class DescriptorSection(Section):
    DESCRIPTORS_FILE: ClassVar[str] = "descriptors.npy"
    PCA_FILE: ClassVar[str] = "pca.npz"
    # the network converted for OpenVINO by the builder (its weights in the .bin beside it);
    # maps built before, or with VLOC_RUNTIME=torch, have none
    OPENVINO_FILE: ClassVar[str] = "descriptor.xml"
    OPENVINO_WEIGHTS_FILE: ClassVar[str] = "descriptor.bin"

    dim: int
    raw_dim: int
    pca: dict[str, Any] | None = None
    preprocessing: dict[str, Any]
    dtype: str = "float32"
    normalised: bool = True
    # [height, width] of the database images (the most common size, EXIF orientation applied):
    # what the query pre-processing options that match the database's size resize and crop to
    # (services/contracts/query_processing.py). Maps built before record none
    database_image_size: list[int] | None = None


class IndexSection(Section):
    INDEX_FILE: ClassVar[str] = "index.faiss"

    factory: str
    metric: str = "inner_product"
    ntotal: int
    rescore: int = 0
    nprobe: int = 16


class DnCSection(Section):
    """Divide&Classify heads (``dnc.npz``) and the cell-restricted index (``restricted.npz``)."""

    MODEL_FILE: ClassVar[str] = "dnc.npz"
    CELLS_FILE: ClassVar[str] = "restricted.npz"

    default_top_n: int
    cell_size_m: float
    unreachable_images: int = 0
    # False when held-out LR@N x the reachable fraction is too low: retrieval stays exhaustive
    restrict_retrieval: bool = True
    restrict_basis: dict[str, Any] | None = None
    cell_lists: dict[str, Any] | None = None


class RerankSection(Section):
    FEATURES_DIR: ClassVar[str] = "local_features"

    preset: str
    config: dict[str, Any]
    default_k: int
    store: dict[str, Any] | None = None


class RefineSettings(Section):
    preset: str = "cpu"
    scale: float = 1.0


class SceneSection(Section):
    """The scene model of the refine stage and its geo-registration (an ENU frame)."""

    SCENE_DIR: ClassVar[str] = "scene"

    file: str
    up: list[float] | None = None
    posed_images: int | None = None
    geo: dict[str, Any]
    refine: RefineSettings = Field(default_factory=RefineSettings)


class SfmSection(Section):
    """A structure-from-motion model of the database images for the refine stage's PnP
    localizer: the COLMAP model itself (``sfm/model``, binary) and, per registered database
    image, the keypoints that observe a 3D point with their descriptors (of ``features``) and point ids
    (``sfm/features.npz``). ``georegistration`` says whether the model frame was mapped to the
    map's ENU frame (``geo``) and how well; when not, poses come back in the model frame only."""

    MODEL_DIR: ClassVar[str] = "sfm/model"
    FEATURES_FILE: ClassVar[str] = "sfm/features.npz"

    # the local features the model is built from and PnP matches with: one of SFM_FEATURES (a
    # str, so a map with another still opens and its pose stage says why it cannot use it), and
    # for XFeat the re-ranking FeatureConfig (to_dict) they were extracted and matched with
    features: str = DEFAULT_SFM_FEATURES
    feature_config: dict[str, Any] | None = None
    source: str
    images: int
    registered_images: int
    models: int = 1
    # which mapping options built a reconstructed model ("colmap defaults", or the relaxed
    # initialization when the defaults registered nothing); "given poses" for a triangulation
    initialization: str | None = None
    points3d: int
    georegistration: dict[str, Any]
    geo: dict[str, Any] | None = None
    localization: dict[str, Any] = Field(default_factory=dict, description="PnP settings and accuracy calibration")

    @property
    def registered(self) -> bool:
        return bool(self.georegistration.get("registered"))


class SequencesSection(Section):
    """The database's runs of frames in travel order (:mod:`services.common.sequences`): what
    sequence windows and the stream tracker move along."""

    RUNS_FILE: ClassVar[str] = "sequences.npz"

    source: str  # what ordered the frames: "timestamp" or "file-order"
    runs: int
    step_m: float  # median distance between consecutive frames of a run
    gap_m: float
    gap_s: float


class Manifest(BaseModel):
    """Everything a server needs to know to load and trust a map. Stage sections (``dnc``,
    ``rerank``, ``scene``) are present when the map was built with that stage."""

    model_config = ConfigDict(extra="allow")

    format: str = FORMAT
    format_version: int = FORMAT_VERSION
    name: str
    version: str
    created_at: str
    model: ModelSection
    descriptor: DescriptorSection
    index: IndexSection
    counts: dict[str, Any]
    frame: dict[str, Any] = Field(description="coordinate frame: wgs84 + the UTM zones present")
    stages: dict[str, StageAvailability]
    # keyed by stage name: services.contracts.stages.Stage owns them, but this module sits below
    # contracts, so the two properties below (its only readers here) spell "retrieve" and "rerank"
    calibration: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description="confidence calibrations per stage"
    )
    source: dict[str, Any] = Field(default_factory=dict)
    files: dict[str, dict[str, Any]] = Field(default_factory=dict, description="relative path -> sha256, bytes")
    dnc: DnCSection | None = None
    rerank: RerankSection | None = None
    scene: SceneSection | None = None
    sfm: SfmSection | None = None
    sequences: SequencesSection | None = None

    @property
    def retrieval_radius_m(self) -> float:
        """The radius a retrieval answer promises: the one its confidence was calibrated for."""
        return float(self.calibration.get("retrieve", {}).get("radius_m", DEFAULT_RADIUS_M))

    @property
    def rerank_radius_m(self) -> float:
        """The radius a verified re-rank answer states, and its place margin's rivals lie beyond:
        its calibration's, else retrieval's."""
        return float((self.calibration.get("rerank") or {}).get("accuracy_m", self.retrieval_radius_m))
