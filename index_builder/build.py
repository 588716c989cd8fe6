"""``vloc build``: geotagged images in, a published map out.

ingest (dataset readers) -> extract global descriptors (progress bar) -> optional PCA ->
FAISS index -> confidence calibration on pseudo-queries (perturbed held-out database images,
index_builder/pseudo_queries.py) -> publish atomically.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from index_builder.chunks import DEFAULT_CHUNK_SIZE, WORK_PREFIX, ExtractionChunks
from index_builder.local_features import DEFAULT_RERANK_K, LocalFeatureStep, calibrate_rerank
from index_builder.pseudo_queries import calibrate_retrieval, calibration_sample, make_pseudo_queries, perturbed_images
from index_builder.refine_calibration import DEFAULT_REFINE_CALIBRATION_RUNS, calibrate_refine
from index_builder.scene import write_scene
from index_builder.thumbnails import ThumbnailWriter, encode_thumbnail
from services.common.datasets import Dataset, Problem, load_dataset
from services.common.errors import DatasetError, InvalidOption, VlocError
from services.common.georegistration import GeoRegistration
from services.common.images import check_image_file, image_file_size, read_image_file
from services.common.manifest import (
    DEFAULT_RADIUS_M,
    DEFAULT_SFM_FEATURES,
    DescriptorSection,
    DnCSection,
    IndexSection,
    Manifest,
)
from services.common.mapstore import ImageTable, MapWriter, check_map_name, check_version_name, sha256_file
from services.common.sequences import write_runs
from services.contracts.options import MAX_TOP_CELLS, MAX_TOP_K
from services.contracts.stages import Stage
from services.descriptor.extractor import PCA, DescriptorExtractor
from services.descriptor.models import DEFAULT_MODEL, MODELS, build_model
from services.descriptor.preprocessing import Preprocess
from services.descriptor.runtime import OpenVINONetwork, make_network
from services.index.dnc import DnCConfig
from services.index.dnc_train import CellSplit, split_cells, train_dnc
from services.index.restricted import CellRestrictedIndex, check_cell_lists_trainable
from services.index.store import DEFAULT_FACTORY, FaissStore, check_enough_to_train, index_from_factory, is_exact
from services.rerank.config import FeatureConfig

log = logging.getLogger("vloc.build")

POSITIVE_RADIUS_M = DEFAULT_RADIUS_M  # what the build calibrates retrieval for (recorded as radius_m)
DEFAULT_TOP_CELLS = 10  # cells searched after classification (docs/dnc.md)
# below this expected recall of the restricted search (held-out LR@N, N = cells searched, times
# the fraction of images it can reach) it would miss the true place too often (typical of small
# maps, thesis ch. 6): the map then keeps retrieval exhaustive
MIN_HELDOUT_LR_TO_RESTRICT = 0.9


@dataclass
class BuildOptions:
    model: str = DEFAULT_MODEL
    model_config: dict[str, Any] = field(default_factory=dict)
    model_weights: str | None = None
    preprocess: Preprocess | None = None  # None: the model's own (ModelSpec.preprocess)
    pca_dim: int | None = None
    pca_whiten: bool = False
    factory: str = DEFAULT_FACTORY
    rescore: int = 200
    batch_size: int = 8
    chunk_size: int = DEFAULT_CHUNK_SIZE  # images per saved extraction chunk of a resumable build
    calibration_queries: int = 200  # pseudo-queries (perturbed held-out images) calibrating retrieval
    dnc: DnCConfig | None = None  # train Divide&Classify heads (vloc build --dnc)
    dnc_top_n: int = DEFAULT_TOP_CELLS
    cell_lists: str = "Flat"  # codec of the cell-restricted index: Flat (exact) or PQ<m> (+ re-score)
    rerank: FeatureConfig | None = None  # cache local features for the re-rank stage
    rerank_k: int = DEFAULT_RERANK_K
    rerank_calibration_queries: int = 60
    scene: Path | None = None  # mesh or point cloud for the refine stage (needs database poses)
    scene_geo: tuple[float, float, float] | None = None  # lat, lon, height of the scene frame's origin
    sfm: bool = False  # reconstruct the database images for the PnP refine method (index_builder/sfm.py)
    colmap_model: Path | None = None  # ... or take this COLMAP model's cameras and poses
    # the reconstruction's local features, one of services.common.manifest.SFM_FEATURES (XFeat:
    # extracted and matched with the re-ranking's XFeat configuration, else xfeat-mnn's)
    sfm_features: str = DEFAULT_SFM_FEATURES
    refine_calibration_runs: int = DEFAULT_REFINE_CALIBRATION_RUNS  # MCLoc runs fitting the refine radius
    refine_preset: str = "cpu"  # the scene's MCLoc schedule (services.pose.mcloc.PRESETS)
    version: str | None = None
    make_current: bool = True
    progress: bool = True

    def __post_init__(self):
        # checked here, so that a build (or a queued one) refuses it before any extraction
        if self.pca_dim is not None and self.pca_dim < 1:
            raise InvalidOption(
                f"--pca-dim {self.pca_dim}: the number of dimensions PCA keeps must be at least 1 "
                "(leave it out to keep the descriptor's own)"
            )
        if self.scene_geo is not None and self.scene is None:
            raise InvalidOption("--scene-geo places a scene model on the globe: it needs --scene")
        # (field, flag, least, most): a count out of these was taken as given (--batch-size 0
        # built as usual) or stored as a map default that every request would then exceed
        counts = [
            ("rescore", "--rescore", 0, None),
            ("batch_size", "--batch-size", 1, None),
            ("chunk_size", "--chunk-size", 1, None),
            ("calibration_queries", "calibration_queries", 1, None),
            ("rerank_calibration_queries", "rerank_calibration_queries", 1, None),
            ("refine_calibration_runs", "--refine-calibration-runs", 0, None),
            ("dnc_top_n", "--top-cells", 1, MAX_TOP_CELLS),
            ("rerank_k", "--rerank-k", 1, MAX_TOP_K),
        ]
        for name, flag, least, most in counts:
            value = getattr(self, name)
            if value < least or (most is not None and value > most):
                bounds = f"at least {least}" if most is None else f"{least} to {most}, a request's own bounds"
                raise InvalidOption(f"{flag} {value}: must be {bounds}")
        if self.version is not None:
            check_version_name(self.version)

    def to_dict(self) -> dict:
        """JSON-ready: nested configurations as dicts, paths as strings, tuples as lists (what a
        queued build job carries, :class:`index_builder.build_job.BuildJob`)."""
        return _options_adapter().dump_python(self, mode="json")

    @classmethod
    def from_dict(cls, values: dict) -> BuildOptions:
        """The inverse of :meth:`to_dict`, every field checked: a wrong type or an unknown field
        raises ``pydantic.ValidationError`` (a ``ValueError``), a bad D&C or re-ranking option
        ``InvalidOption``."""
        return _options_adapter().validate_python(values)


@functools.cache
def _options_adapter():
    from pydantic import TypeAdapter

    return TypeAdapter(BuildOptions)


@dataclass
class BuildResult:
    manifest: Manifest
    path: Path
    seconds: dict[str, float]
    problems: list[str]
    chunks: dict[str, int] = field(default_factory=dict)  # resumable builds: {"total", "reused"}


def without_unreadable_images(dataset: Dataset, progress: bool) -> Dataset:
    """The dataset less the images vloc cannot decode (not an image, a format it does not take,
    too large, a damaged header, pixel data cut short), each moved to the problems with its
    reason: skipped and reported like a malformed name, before any extraction, instead of
    stopping the build at the first one (:func:`check_image_file` decodes every file)."""

    def problem(record) -> Problem | None:
        try:
            check_image_file(dataset.root / record.path)
        except (OSError, VlocError) as exc:
            return Problem(record.path, getattr(exc, "message", None) or str(exc))
        return None

    kept, problems = [], list(dataset.problems)
    with ThreadPoolExecutor(os.cpu_count() or 1) as pool:  # decoders release the GIL
        checked = pool.map(problem, dataset.records)
        bar = tqdm(checked, total=len(dataset.records), desc="checking images", unit="img", disable=not progress)
        for record, found in zip(dataset.records, bar):
            if found is None:
                kept.append(record)
            else:
                problems.append(found)
    if not kept:
        raise DatasetError(f"{dataset.root}: none of its {len(problems)} images can be read; the first, {problems[0]}")
    return replace(dataset, records=kept, problems=problems)


# two listings of one file nearer than this are one photo listed twice (a folder copied into
# itself, a CSV row repeated), not two photos of one place
SAME_PLACE_M = 1.0


def without_copies(dataset: Dataset) -> Dataset:
    """The dataset less the byte-for-byte copies of an image listed before them at the same
    place, each moved to the problems naming the image it copies: a photo in the map twice is
    its own nearest neighbour, which retrieval and the build's calibration would both read as
    a second view. The same bytes at another place (a video's blank frames, a train's stops)
    are kept, with one warning. Only files that share their size with another are read."""
    records = dataset.records
    by_size: dict[int, list[int]] = {}
    for i, record in enumerate(records):
        by_size.setdefault((dataset.root / record.path).stat().st_size, []).append(i)
    first_of: dict[str, int] = {}
    copy_of: dict[int, int] = {}
    elsewhere = []
    for group in (g for g in by_size.values() if len(g) > 1):
        for i in group:
            j = first_of.setdefault(sha256_file(dataset.root / records[i].path), i)
            if j == i:
                continue
            a, b = records[i], records[j]
            same_zone = (a.zone, a.letter) == (b.zone, b.letter)
            if same_zone and np.hypot(a.east - b.east, a.north - b.north) < SAME_PLACE_M:
                copy_of[i] = j
            else:
                elsewhere.append((a.path, b.path))
    if elsewhere:
        log.warning(
            "the same bytes at different places: %d images (e.g. %s, as %s): kept, but retrieval "
            "cannot tell them apart (blank frames?)",
            len(elsewhere),
            *elsewhere[0],
        )
    if not copy_of:
        return dataset
    problems = list(dataset.problems) + [
        Problem(records[i].path, f"a copy of {records[j].path} (the same bytes at the same place): kept once")
        for i, j in sorted(copy_of.items())
    ]
    return replace(dataset, records=[r for i, r in enumerate(records) if i not in copy_of], problems=problems)


def read_dataset_image(dataset: Dataset, i: int) -> np.ndarray:
    path = dataset.root / dataset.records[i].path
    try:
        return read_image_file(path)
    except (OSError, VlocError) as exc:  # it decoded in the check: changed since, it stops the build
        raise DatasetError(
            f"cannot read {path}: {getattr(exc, 'message', exc)}; the build stops and publishes nothing: "
            "replace or remove the file and build again"
        ) from None


# database images whose header is read for the map's database image size: enough to find the
# common size of a camera's frames, cheap on a million-image map
SIZE_SAMPLE = 256


def database_image_size(dataset: Dataset) -> list[int]:
    """[height, width] most common among an evenly spaced sample of the database images (ties:
    the first seen): what the query pre-processing options sized to the database use."""
    records = dataset.records
    step = max(1, len(records) // SIZE_SAMPLE)
    sizes = Counter(image_file_size(dataset.root / r.path) for r in records[::step])
    return list(sizes.most_common(1)[0][0])


def extract_dataset(
    dataset: Dataset,
    extractor: DescriptorExtractor,
    progress: bool = True,
    desc: str = "descriptors",
    on_image=None,
    start: int = 0,
    stop: int | None = None,
    bar=None,
) -> np.ndarray:
    """Descriptors of the images ``start:stop`` (default: every image) of ``dataset``;
    ``on_image(i, rgb)`` sees each decoded image once (the builder makes thumbnails there
    instead of decoding twice). ``bar``: a tqdm bar to advance instead of a new one."""
    stop = len(dataset.records) if stop is None else stop

    def load(i: int) -> np.ndarray:
        rgb = read_dataset_image(dataset, start + i)
        if on_image:
            on_image(start + i, rgb)
        return rgb

    if bar is not None:
        return extractor.extract_stream(stop - start, load, bar)
    with tqdm(total=stop - start, desc=desc, unit="img", disable=not progress, dynamic_ncols=True) as bar:
        return extractor.extract_stream(stop - start, load, bar)


def work_key(source: Path, image_root: Path | None, name: str, options: BuildOptions, dataset: Dataset) -> str:
    """What a resumable build's saved chunks depend on: the source, the options (all but the
    progress bar) and the image list (paths, sizes, modification times): a re-run of the same
    job finds its chunks, a changed dataset or option starts afresh."""
    images = []
    for record in dataset.records:
        st = (dataset.root / record.path).stat()
        images.append((str(record.path), st.st_size, st.st_mtime_ns))
    options_dict = {k: v for k, v in options.to_dict().items() if k != "progress"}
    blob = json.dumps(
        {
            "source": str(source),
            "image_root": str(image_root) if image_root else None,
            "name": name,
            "options": options_dict,
            "images": images,
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def extract_in_chunks(
    dataset: Dataset, extractor: DescriptorExtractor, chunks: ExtractionChunks, thumbnails, local, progress, on_progress
) -> np.ndarray:
    """:func:`extract_dataset` chunk by chunk, each chunk's descriptors and thumbnails saved as
    it finishes; chunks a crashed run of the same build saved are loaded, not extracted again
    (with re-ranking, their images are decoded again for the local features)."""
    parts = []
    with tqdm(total=len(dataset), desc="descriptors", unit="img", disable=not progress, dynamic_ncols=True) as bar:
        for c in range(chunks.count):
            lo, hi = chunks.bounds(c)
            saved = chunks.load(c)
            if saved is not None:
                descriptors, encoded = saved
                for i, data in zip(range(lo, hi), encoded):
                    thumbnails.add_encoded(i, data)
                    if local:
                        local.add(i, read_dataset_image(dataset, i))
                bar.update(hi - lo)
            else:
                encoded = []

                def on_image(i: int, rgb: np.ndarray, encoded=encoded) -> None:
                    encoded.append(encode_thumbnail(rgb))
                    thumbnails.add_encoded(i, encoded[-1])
                    if local:
                        local.add(i, rgb)

                descriptors = extract_dataset(dataset, extractor, on_image=on_image, start=lo, stop=hi, bar=bar)
                chunks.save(c, descriptors, encoded)
            parts.append(descriptors)
            if on_progress:
                on_progress({"chunks_done": c + 1, "chunks_total": chunks.count, "chunks_reused": chunks.reused})
    log.info(
        "extraction: %d chunks of %d images, %d reused from an earlier run, %d extracted",
        chunks.count,
        chunks.size,
        chunks.reused,
        chunks.count - chunks.reused,
    )
    return np.concatenate(parts) if parts else np.empty((0, extractor.raw_dim), np.float32)


def check_build_request(source: Path, name: str, options: BuildOptions, maps_dir: Path | None = None) -> None:
    """What can be checked without reading the images, before the minutes of extraction they
    cost (and, for a queued build, before it waits in the queue): the map's name, that the
    dataset and the scene or COLMAP model exist, that the maps directory is not a file."""
    check_map_name(name)
    if not Path(source).exists():
        raise DatasetError(f"{source} does not exist")
    if maps_dir is not None and Path(maps_dir).exists() and not Path(maps_dir).is_dir():
        raise DatasetError(f"the maps directory {maps_dir} is a file, not a folder")
    if maps_dir is not None and options.version and (Path(maps_dir) / name / options.version).exists():
        raise FileExistsError(f"map {name} already has a version {options.version}: choose another --version")
    for flag, path in (("--scene", options.scene), ("--colmap-model", options.colmap_model)):
        if path is not None and not Path(path).exists():
            raise DatasetError(f"{flag} {path}: no such file or folder")


def build_map(
    source: Path,
    maps_dir: Path,
    name: str,
    options: BuildOptions = BuildOptions(),
    image_root: Path | None = None,
    resume: bool = False,
    on_progress=None,
) -> BuildResult:
    """Build and publish the map ``name``. ``resume``: extract in chunks of
    ``options.chunk_size`` saved in a work directory (``<maps>/<name>/.work-<key>``, see
    :func:`work_key`) so that a re-run after a crash extracts only what is missing; it is removed
    once the map is published. ``on_progress(dict)`` sees each finished chunk."""
    seconds: dict[str, float] = {}
    start = time.perf_counter()
    check_build_request(source, name, options, maps_dir)
    dataset = without_copies(without_unreadable_images(load_dataset(Path(source), image_root), options.progress))
    problems = [str(p) for p in dataset.problems]
    for problem in problems[:20]:
        log.warning("skipped %s", problem)
    if len(problems) > 20:
        log.warning("... and %d more skipped files", len(problems) - 20)
    log.info("dataset %s: %d images (%s), %d skipped", source, len(dataset), dataset.source, len(problems))
    table = ImageTable.from_records(dataset.records)
    if options.sfm_features != DEFAULT_SFM_FEATURES:  # refused before any extraction, not after
        if not options.sfm:
            raise DatasetError(f"--sfm-features {options.sfm_features} needs --sfm")
        from index_builder.sfm import check_sfm_features

        check_sfm_features(options.sfm_features, table, options.colmap_model)
    if options.refine_preset != BuildOptions.refine_preset and not options.scene:
        raise DatasetError(f"--refine-preset {options.refine_preset} needs --scene (MCLoc refines over a scene model)")
    if options.scene:  # refused before any extraction: a schedule this machine cannot run or calibrate
        from services.pose.mcloc import check_preset_runs_here

        check_preset_runs_here(options.refine_preset)
    chunks = None
    if resume:
        key = work_key(Path(source), image_root, name, options, dataset)
        chunks = ExtractionChunks(
            Path(maps_dir) / check_map_name(name) / f"{WORK_PREFIX}{key}", len(table), options.chunk_size
        )
    seconds["ingest"] = time.perf_counter() - start
    model, model_config = build_model(options.model, weights=options.model_weights, **options.model_config)
    # a factory FAISS refuses, or one this map has too few images to train, fails now
    check_enough_to_train(
        index_from_factory(options.pca_dim or model.dim, options.factory), options.factory, len(table)
    )
    dnc_split = None
    if options.dnc:
        check_cell_lists_trainable(options.cell_lists, len(table))
        # its cells and held-out split come from the coordinates alone: refused now, not after
        # extraction, and trained with
        dnc_split = split_cells(table.east, table.north, table.zone, np.array(table.letter), options.dnc)
    if options.preprocess is None:
        options = replace(options, preprocess=MODELS[options.model].preprocess)
    network = make_network(
        model, json.dumps({"name": options.model, "config": model_config, "weights": options.model_weights})
    )
    extractor = DescriptorExtractor(network, options.preprocess, batch_size=options.batch_size)
    if chunks:
        chunks.claim()  # the same job queued twice: the second fails here, not into the first's chunks
    try:
        # everything is written into the writer's staging directory; leaving this block by an
        # exception (or Ctrl-C) deletes it and leaves the published map untouched
        with MapWriter(maps_dir, name, options.version) as writer:
            result = _build_into(
                writer,
                source,
                dataset,
                table,
                problems,
                extractor,
                model_config,
                options,
                seconds,
                start,
                dnc_split,
                chunks,
                on_progress,
            )
        if chunks:
            result.chunks = {"total": chunks.count, "reused": chunks.reused, "size": chunks.size}
            chunks.remove()  # published: nothing left to resume
            chunks.remove_unowned_siblings()  # nor in what earlier builds of this map left behind
    finally:
        if chunks:
            chunks.release()  # a failed build leaves its chunks, unowned, for its next try
    return result


def _build_into(
    writer: MapWriter,
    source,
    dataset,
    table,
    problems,
    extractor,
    model_config,
    options,
    seconds,
    start,
    dnc_split: CellSplit | None,
    chunks: ExtractionChunks | None = None,
    on_progress=None,
) -> BuildResult:
    thumbnails = ThumbnailWriter(writer.dir, len(table))
    local = LocalFeatureStep(writer.dir, options.rerank) if options.rerank else None

    def on_image(i: int, rgb: np.ndarray) -> None:
        thumbnails.add(i, rgb)
        if local:
            local.add(i, rgb)

    t = time.perf_counter()
    if chunks is not None:
        raw = extract_in_chunks(dataset, extractor, chunks, thumbnails, local, options.progress, on_progress)
    else:
        raw = extract_dataset(dataset, extractor, options.progress, on_image=on_image)
    thumbnails.close()
    local_header = local.close() if local else None
    seconds["extract"] = time.perf_counter() - t
    seconds["extract_model"] = extractor.model_seconds

    pca = None
    if options.pca_dim is not None:
        if options.pca_dim > min(raw.shape):
            raise DatasetError(
                f"--pca-dim {options.pca_dim} needs at least that many images and descriptor dims; have {raw.shape}"
            )
        pca = PCA.fit(raw, options.pca_dim, options.pca_whiten)
        descriptors = pca(raw)
    else:
        descriptors = raw

    t = time.perf_counter()
    store = FaissStore.build(descriptors, options.factory, options.rescore)
    seconds["index"] = time.perf_counter() - t
    t = time.perf_counter()

    def describe(images: list[np.ndarray]) -> np.ndarray:
        raw_queries = extractor.extract_many(images)
        return pca(raw_queries) if pca else raw_queries

    def load(i: int) -> np.ndarray:
        return read_dataset_image(dataset, i)

    def describe_draws(rows: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Pseudo-queries of the images ``rows``, drawn as the retrieval's are (a split smaller
        than ``calibration_queries`` in passes, a larger one once each): the draws' positions in
        ``rows`` and their descriptors."""
        drawn = calibration_sample(len(rows), max(options.calibration_queries, len(rows)), seed)
        return drawn, describe(perturbed_images(rows[drawn], load, seed)[0])

    sample = calibration_sample(len(table), options.calibration_queries)
    pseudo = make_pseudo_queries(sample, load, describe, table, POSITIVE_RADIUS_M, progress=options.progress)
    calibration = calibrate_retrieval(pseudo, table, store, POSITIVE_RADIUS_M)
    seconds["calibrate"] = time.perf_counter() - t

    stages = {
        Stage.CLASSIFY: {"available": False, "reason": "map built without Divide&Classify heads (vloc build --dnc)"},
        Stage.RETRIEVE: {"available": True},
        Stage.RERANK: {"available": False, "reason": "map built without local features"},
        Stage.REFINE: {"available": False, "reason": "map has no scene or SfM model for pose refinement"},
    }
    sections: dict[str, Any] = {}
    if options.dnc is not None:
        t = time.perf_counter()
        sections["dnc"] = write_dnc(
            writer.dir,
            descriptors,
            table,
            options.dnc,
            dnc_split,
            options.dnc_top_n,
            options.cell_lists,
            options.rescore,
            lambda rows: describe_draws(rows, seed=1),
        )
        stages[Stage.CLASSIFY] = {"available": True}
        seconds["dnc"] = time.perf_counter() - t

    calibrations = {Stage.RETRIEVE: calibration}
    if local:
        t = time.perf_counter()
        calibrations[Stage.RERANK] = calibrate_rerank(
            writer.dir,
            options.rerank,
            table,
            pseudo,
            store,
            options.rerank_calibration_queries,
            options.rerank_k,
            progress=options.progress,
        )
        sections["rerank"] = {
            "preset": options.rerank.name,
            "config": options.rerank.to_dict(),
            "default_k": options.rerank_k,
            "store": local_header,
        }
        stages[Stage.RERANK] = {"available": True}
        seconds["rerank_calibrate"] = time.perf_counter() - t
    sections["sequences"] = write_runs(writer.dir, dataset.records)
    if options.scene:
        sections["scene"] = write_scene(
            writer.dir, Path(options.scene), options.scene_geo, table, options.refine_preset
        )
        if options.refine_calibration_runs:
            t = time.perf_counter()
            scene = sections["scene"]
            calibrations[Stage.REFINE] = calibrate_refine(
                writer.dir / scene["file"],
                scene["up"],
                table,
                load,
                options.refine_calibration_runs,
                scene["refine"]["preset"],
                scene["refine"]["scale"],
                progress=options.progress,
            )
            seconds["refine_calibrate"] = time.perf_counter() - t
        stages[Stage.REFINE] = {"available": True}
    if options.sfm or options.colmap_model:
        from index_builder.sfm import write_sfm  # pycolmap loads only for maps that use it
        from services.pose.sfm_features import build_feature_config, sfm_features

        t = time.perf_counter()
        config = build_feature_config(options.sfm_features, options.rerank)
        sections["sfm"] = write_sfm(
            writer.dir,
            dataset,
            table,
            descriptors,
            options.colmap_model,
            anchor=GeoRegistration(*options.scene_geo) if options.scene and options.scene_geo else None,
            progress=options.progress,
            # a mesh gives posed database keypoints their depth: lifted, not triangulated
            scene_mesh=(writer.dir / sections["scene"]["file"], sections["scene"]["up"]) if options.scene else None,
            kind=sfm_features(options.sfm_features, config),
        )
        stages[Stage.REFINE] = {"available": True}
        seconds["sfm"] = time.perf_counter() - t

    weights_sha = sha256_file(Path(options.model_weights)) if options.model_weights else None
    writer.save_images(table)
    np.save(writer.dir / DescriptorSection.DESCRIPTORS_FILE, descriptors.astype(np.float32))
    store.save(writer.dir / IndexSection.INDEX_FILE)
    if pca:
        pca.save(writer.dir / DescriptorSection.PCA_FILE)
    if isinstance(extractor.network, OpenVINONetwork):  # the server reads it instead of converting
        extractor.network.save(writer.dir / DescriptorSection.OPENVINO_FILE)
    zones = sorted({f"{zone}{letter}" for zone, letter in zip(table.zone.tolist(), table.letter)})
    manifest = writer.publish(
        {
            "model": {
                "name": options.model,
                "config": model_config,
                "weights": options.model_weights,
                "weights_sha256": weights_sha,
            },
            "descriptor": {
                "dim": int(descriptors.shape[1]),
                "raw_dim": int(raw.shape[1]),
                "pca": {"dim": pca.dim, "whiten": pca.whiten} if pca else None,
                "preprocessing": options.preprocess.to_dict(),
                "database_image_size": database_image_size(dataset),
                "dtype": "float32",
                "normalised": True,
            },
            "index": {
                "factory": options.factory,
                "metric": "inner_product",
                "ntotal": store.ntotal,
                "rescore": 0 if is_exact(options.factory) else options.rescore,
            },
            "counts": {"images": len(table), "skipped": len(problems), "zones": zones},
            "frame": {"type": "wgs84", "utm_zones": zones},
            "stages": stages,
            "calibration": calibrations,
            "source": {"path": str(source), "reader": dataset.source, "options": _jsonable(asdict(options))},
            **sections,
        },
        make_current=options.make_current,
    )
    seconds["total"] = time.perf_counter() - start
    log.info(
        "%s map %s/%s (%d images) in %.1f s",
        "published" if options.make_current else "wrote (not published)",
        writer.name,
        manifest.version,
        len(table),
        seconds["total"],
    )
    return BuildResult(manifest, writer.published, seconds, problems)


def write_dnc(
    directory: Path,
    descriptors: np.ndarray,
    table: ImageTable,
    config: DnCConfig,
    split: CellSplit,
    top_n: int,
    cell_lists: str = "Flat",
    rescore: int = 200,
    describe_heldout=None,
) -> dict:
    """Train the Divide&Classify heads, build the cell-restricted index, write both; returns
    the manifest section. ``describe_heldout(rows)``: pseudo-queries of the held-out images
    ``rows``, as :func:`train_dnc` takes them, that the confidence is fit on (default: the
    images themselves);
    ``split``: the images' :func:`split_cells` with ``config``."""
    model = train_dnc(
        descriptors,
        table.east,
        table.north,
        table.zone,
        np.array(table.letter),
        table.lat,
        table.lon,
        config,
        describe_heldout,
        split,
    )
    report = model.report
    log.info(
        "D&C: %d cells, %d trained (min %d images: dropped %d cells, %d images); held-out LR@1 %.1f%%",
        len(model.cells),
        report["trained_cells"],
        report["min_images"],
        report["dropped_cells"],
        report["dropped_images"],
        100 * report["heldout_lr"]["1"],
    )
    section = model.save(directory / DnCSection.MODEL_FILE)
    trained = np.zeros(len(split.assignment.table), bool)
    trained[model.class_cell] = True
    restricted = CellRestrictedIndex.build(descriptors, split.assignment, trained, codec=cell_lists, rescore=rescore)
    with open(directory / DnCSection.CELLS_FILE, "wb") as handle:
        np.savez(handle, **restricted.to_arrays())
    basis = restriction_basis(report["heldout_lr"], restricted.unreachable_images, len(descriptors), top_n)
    restrict = basis.pop("restrict")
    if not restrict:
        log.warning(
            "D&C is weak on this map (held-out LR@%d %.0f%% x %.0f%% of images reachable = %.0f%% < %.0f%%): "
            "retrieval will stay exhaustive",
            basis["n"],
            100 * basis["heldout_lr"],
            100 * basis["reachable_fraction"],
            100 * basis["expected_recall"],
            100 * MIN_HELDOUT_LR_TO_RESTRICT,
        )
    return {
        **section,
        "default_top_n": top_n,
        "cell_size_m": config.cell_size_m,
        "unreachable_images": restricted.unreachable_images,
        "restrict_retrieval": restrict,
        "cell_lists": {
            "codec": restricted.codec,
            "rescore": restricted.rescore,
            "ram_bytes_per_image": round(restricted.memory_bytes() / len(descriptors), 1),
        },
        "restrict_basis": basis,
    }


def restriction_basis(heldout_lr_by_n: dict, unreachable_images: int, images: int, top_n: int) -> dict:
    """Whether a map restricts its retrieval to the predicted cells, and why (``restrict`` plus
    the manifest's ``restrict_basis``)."""
    # what restricted retrieval needs is the true cell among the top_n searched (held-out LR@top_n)
    # and the image to be in a list the search can reach: images of dropped cells with no trained
    # neighbour never are, and the held-out split cannot see them (it samples trained cells)
    basis_n = max((n for n in map(int, heldout_lr_by_n) if n <= top_n), default=1)
    heldout_lr = heldout_lr_by_n[str(basis_n)]
    reachable = 1.0 - unreachable_images / images
    expected = heldout_lr * reachable
    return {
        "restrict": bool(expected >= MIN_HELDOUT_LR_TO_RESTRICT),
        "n": basis_n,
        "heldout_lr": heldout_lr,
        "reachable_fraction": round(reachable, 4),
        "expected_recall": round(expected, 4),
        "min": MIN_HELDOUT_LR_TO_RESTRICT,
    }


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value
