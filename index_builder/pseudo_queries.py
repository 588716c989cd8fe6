"""Pseudo-queries: what a map can tell about its own queries before it has any.

Leave-one-out on the database's own images misleads both ways: on a near-duplicate sequence
(the corridor) a database frame finds its twin and every answer looks right (D&C said 0.99 where
real queries are right 70 % of the time); on a map of one photo per place (toy_sf) the held-out
image has no neighbour left and every answer looks wrong (confidence 0.00 on queries that were
all right). A real query is a *different photograph* of a place the map has. So the build holds
out a sample of database images, changes each the way a query differs from the database image
of its place — a crop of another framing, another scale, exposure, colour cast, blur, an
occluder in front — and scores it against the map with its own original kept (the place is in
the map, as for a real query) but its near-duplicates at the same spot not preferred over the
rest: whether it is right is whether the top answer lies within the map's radius of it.

The perturbations are drawn, per image, from ranges wide enough that some pseudo-queries fail
(a calibration of only right answers says nothing about wrong ones); the fit is shrunk toward a
prior anyway (:class:`services.common.calibration.Calibration`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# ranges of the perturbations (uniform per pseudo-query): what separates a query from the
# database image of its place in the VPR fixtures (another framing, camera, season, hour)
CROP_AREA = (0.45, 1.0)  # share of the image a crop keeps (another framing or zoom)
CROP_ASPECT_JITTER = 0.25  # its aspect ratio differs from the image's by up to this factor
SCALE = (0.35, 1.0)  # resolution of the query relative to the database image
GAMMA = (0.5, 2.0)  # exposure (a gamma curve) ...
GAIN = (0.55, 1.45)  # ... and brightness
COLOUR_GAIN = 0.25  # per-channel white-balance gains within 1 +- this
BLUR_SIGMA_PX = (0.0, 2.5)  # defocus / motion, in pixels of the scaled image
OCCLUDER_AREA = (0.0, 0.3)  # a flat rectangle in front (a car, a pedestrian, a sign)
NOISE_SIGMA = 6.0  # sensor noise, in 8-bit levels at most
# strengths are drawn uniformly in [0, MAX_STRENGTH]: the ranges' far ends destroy most images
# (at strength 0.66-1 only 12 % of the corridor's pseudo-queries were right, where its real
# queries are right 85 % of the time); docs/calibration.md says how this was chosen and on
# which fixtures it was then checked
MAX_STRENGTH = 0.5
MIN_SIDE_PX = 16  # never smaller than this (nordland frames are 64x32)


@dataclass(frozen=True)
class Perturbation:
    """One pseudo-query's draw, kept so a test or a report can say what was done."""

    crop: tuple[int, int, int, int]  # x0, y0, width, height in the original image
    scale: float
    gamma: float
    gain: float
    colour: tuple[float, float, float]
    blur_sigma_px: float
    occluder: tuple[float, float, float, float] | None  # x, y, w, h as fractions of the output
    noise_sigma: float


def _toward(identity: float, extreme: float, strength: float, rng: np.random.Generator) -> float:
    """A draw between the identity and ``strength`` of the way to the range's extreme."""
    return float(identity + (extreme - identity) * strength * rng.uniform(0.0, 1.0))


def draw_perturbation(shape: tuple[int, ...], rng: np.random.Generator, strength: float) -> Perturbation:
    """A random perturbation at most ``strength`` (0: none, 1: the ranges' extremes) of the way
    from the unchanged image, every change drawn independently."""
    h, w = shape[:2]
    area = _toward(1.0, CROP_AREA[0], strength, rng)
    aspect = np.exp(_toward(0.0, CROP_ASPECT_JITTER, strength, rng) * rng.choice((-1, 1)))
    cw = int(np.clip(round(w * np.sqrt(area * aspect)), min(MIN_SIDE_PX, w), w))
    ch = int(np.clip(round(h * np.sqrt(area / aspect)), min(MIN_SIDE_PX, h), h))
    x0, y0 = int(rng.integers(0, w - cw + 1)), int(rng.integers(0, h - ch + 1))
    occluded = _toward(0.0, OCCLUDER_AREA[1], strength, rng)
    occluder = None
    if occluded > 0.02:
        ow = float(np.sqrt(occluded * rng.uniform(0.5, 2.0)))
        oh = float(min(occluded / ow, 1.0))
        ow = min(ow, 1.0)
        occluder = (float(rng.uniform(0, 1 - ow)), float(rng.uniform(0, 1 - oh)), ow, oh)
    return Perturbation(
        crop=(x0, y0, cw, ch),
        scale=_toward(1.0, SCALE[0], strength, rng),
        gamma=float(np.exp(_toward(0.0, np.log(GAMMA[rng.integers(2)]), strength, rng))),
        gain=_toward(1.0, GAIN[rng.integers(2)], strength, rng),
        colour=tuple(_toward(1.0, 1.0 + COLOUR_GAIN * rng.choice((-1, 1)), strength, rng) for _ in range(3)),
        blur_sigma_px=_toward(0.0, BLUR_SIGMA_PX[1], strength, rng),
        occluder=occluder,
        noise_sigma=_toward(0.0, NOISE_SIGMA, strength, rng),
    )


def apply_perturbation(rgb: np.ndarray, p: Perturbation, rng: np.random.Generator) -> np.ndarray:
    """The pseudo-query image: ``rgb`` (uint8 HxWx3) cropped, rescaled, re-exposed, colour-cast,
    blurred, occluded and noised as ``p`` says."""
    x0, y0, cw, ch = p.crop
    out = rgb[y0 : y0 + ch, x0 : x0 + cw]
    size = (max(MIN_SIDE_PX, round(cw * p.scale)), max(MIN_SIDE_PX, round(ch * p.scale)))
    out = cv2.resize(out, size, interpolation=cv2.INTER_AREA if p.scale < 1 else cv2.INTER_LINEAR)
    x = out.astype(np.float32) / 255.0
    x = np.clip(p.gain * np.power(x, p.gamma) * np.asarray(p.colour, np.float32), 0.0, 1.0)
    if p.blur_sigma_px > 0.3:
        x = cv2.GaussianBlur(x, (0, 0), p.blur_sigma_px)
    if p.occluder is not None:
        oh, ow = x.shape[:2]
        fx, fy, fw, fh = p.occluder
        x[int(fy * oh) : int((fy + fh) * oh), int(fx * ow) : int((fx + fw) * ow)] = rng.uniform(0, 1, 3)
    x = x * 255.0 + rng.normal(0.0, p.noise_sigma, x.shape)
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


def pseudo_query(rgb: np.ndarray, rng: np.random.Generator, strength: float) -> np.ndarray:
    """A pseudo-query of ``rgb`` with a fresh random perturbation of at most ``strength``."""
    return apply_perturbation(rgb, draw_perturbation(rgb.shape, rng, strength), rng)


@dataclass
class PseudoQueries:
    """Held-out database images as queries: ``images[r]`` is a perturbation of database image
    ``sample[r]`` (kept for the stages that need pixels: re-ranking's local features),
    ``descriptors[r]`` its global descriptor (the map's extractor, PCA included), and
    ``exclude[r]`` whether its own image leaves the map while it is scored: yes when the map has
    another image of its place (within the radius), so the query must find the place through
    its neighbours, as a real query finds it through images taken at other moments; no when the
    image is its place's only one (a map of one photo per place), since a real query of that
    place has only that photo to find."""

    sample: np.ndarray
    images: list[np.ndarray]
    descriptors: np.ndarray
    exclude: np.ndarray
    strengths: np.ndarray

    @property
    def weights(self) -> np.ndarray:
        """Each pseudo-query's weight in a fit: 1 / the pseudo-queries of its image, so a small
        map drawn several times per image still counts each image once."""
        return 1.0 / np.bincount(self.sample)[self.sample]

    def exclusion(self, row: int) -> int | None:
        """The database id to leave out of pseudo-query ``row``'s results, if any."""
        return int(self.sample[row]) if self.exclude[row] else None


def calibration_sample(images: int, count: int, seed: int = 0) -> np.ndarray:
    """The database images the build draws ``count`` pseudo-queries of. A map of at least
    ``count`` images: that many of them, at random, once each. A smaller map: every image, in
    passes, each pass a fresh perturbation of each (the last pass a random part), because a fit on
    one draw per image of a 17- or 111-image map swings with the draw (landmarks' 18 images: mean
    confidence on its real queries 0.40 to 0.78 over five seeds; docs/calibration.md); the fit
    weighs each image's draws together as one image (:attr:`PseudoQueries.weights`)."""
    rng = np.random.default_rng(seed)
    if images >= count:
        return np.sort(rng.choice(images, size=count, replace=False))
    passes, rest = divmod(count, images)
    return np.r_[np.tile(np.arange(images), passes), np.sort(rng.choice(images, size=rest, replace=False))]


def has_neighbour(table, i: int, radius_m: float) -> bool:
    """Whether database image ``i`` has another image within ``radius_m``."""
    d = table.distances_m(i)
    d[i] = np.inf
    return bool((d <= radius_m).any())


def perturbed_images(sample, load, seed: int, progress: bool = False, desc: str = "pseudo-queries"):
    """(images, strengths): a perturbation of each database image in ``sample`` (``load(i)``
    decodes image ``i``), its strength drawn uniformly in [0, MAX_STRENGTH]: queries differ from the
    database by an amount the map cannot know, from hardly at all (the same camera an hour
    later) to a lot (another season, another photographer)."""
    from tqdm import tqdm

    rng = np.random.default_rng(seed)
    strengths = rng.uniform(0.0, MAX_STRENGTH, len(sample))
    images = [
        pseudo_query(load(int(i)), rng, s)
        for i, s in tqdm(list(zip(sample, strengths)), desc=desc, unit="img", disable=not progress, dynamic_ncols=True)
    ]
    return images, strengths


def make_pseudo_queries(
    sample: np.ndarray, load, describe, table, radius_m: float, seed: int = 0, progress: bool = True
) -> PseudoQueries:
    """Pseudo-queries of database images ``sample``: :func:`perturbed_images`, described by
    ``describe(images) -> (n, D)`` (the map's global descriptor, PCA included)."""
    images, strengths = perturbed_images(sample, load, seed, progress)
    descriptors = describe(images)
    exclude = np.array([has_neighbour(table, int(i), radius_m) for i in sample], dtype=bool)
    return PseudoQueries(np.asarray(sample), images, descriptors, exclude, strengths)


def image_distance_m(table, i: int, j: int) -> float:
    """Metres between database images ``i`` and ``j``."""
    return float(table.distances_m(i, [j])[0])


def pseudo_retrieval(pseudo: PseudoQueries, table, store, radius_m: float, k: int = 20):
    """Each pseudo-query's retrieval (its own image left out where :attr:`PseudoQueries.exclude`
    says): rows with candidates, their top-k ids, the retrieval margin (the evidence the
    cascade's confidence reads, :func:`services.common.calibration.retrieval_margin`) and the
    top-1 error in metres."""
    from services.common.calibration import retrieval_margin

    result = store.search(pseudo.descriptors, k + 1)
    rows, ids_out, margins, errors = [], [], [], []
    for row, i in enumerate(pseudo.sample):
        left_out = pseudo.exclusion(row)
        keep = (result.ids[row] >= 0) & (result.ids[row] != (-1 if left_out is None else left_out))
        ids, sims = result.ids[row][keep][:k], result.similarities[row][keep][:k]
        if len(ids) == 0:
            continue
        rows.append(row)
        ids_out.append(ids)
        margins.append(retrieval_margin(table, ids, sims, radius_m))
        errors.append(image_distance_m(table, int(i), int(ids[0])))
    return np.asarray(rows, int), ids_out, np.asarray(margins), np.asarray(errors)


def calibrate_retrieval(pseudo: PseudoQueries, table, store, radius_m: float) -> dict:
    """The retrieve stage's confidence: P(top image within ``radius_m``) from the margin, fit
    on the pseudo-queries (shrunk toward the prior: a map whose pseudo-queries are all right or
    all wrong still gets a confidence that says so without saying 0 or 1)."""
    from services.common.calibration import Calibration

    rows, _, margins, errors = pseudo_retrieval(pseudo, table, store, radius_m)
    if len(rows) == 0:
        return {"kind": "none", "reason": "a map of one image has nothing to calibrate on"}
    calibration = Calibration.fit({"margin": margins}, errors <= radius_m, sample_weight=pseudo.weights[rows]).to_dict()
    calibration["method"] = METHOD
    calibration["radius_m"] = radius_m
    calibration["images"] = int(len(np.unique(pseudo.sample[rows])))
    return calibration


METHOD = "pseudo-queries: perturbed held-out database images"
