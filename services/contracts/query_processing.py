"""Query pre/post-processing of the retrieve stage (thesis ch. 3.4.8): which views of a query
photo the descriptor stage extracts, and how their descriptors or their matches are merged.

Pre-processing (the views; sizes come from the map: its preprocessing applied to its database
images' size, ``DescriptorSection.database_image_size``):

* ``single``: the map's own preprocessing, isotropic (what the database images went through);
* ``hard_resize``: anisotropic resize to the database images' network input size;
* ``central_crop``: isotropic resize until the query covers that size, then its central crop;
* ``five_crops_*``: five squares (four corners and the centre) of the database's shorter edge,
  from the query resized isotropically to that shorter side;
* ``multi_scale``: the single view at :data:`MULTI_SCALES` of its size.

Post-processing (how views become one ranked list): ``mean`` averages the views' descriptors
into one (five crops, multi-scale); ``nearest`` ranks each database image by its best
similarity over the crops (the crop nearest to it); ``voting`` lets each crop's top
:data:`VOTING_TOP` vote, ranking by votes, ties by best similarity.
"""

from __future__ import annotations

from enum import StrEnum

import numpy as np

MULTI_SCALES = (0.7, 1.0, 1.4)  # relative to the single view's size
VOTING_TOP = 20  # predictions per crop that vote (the thesis's top-20)
FIVE_CROPS = 5


class QueryProcessing(StrEnum):
    SINGLE = "single"
    HARD_RESIZE = "hard_resize"
    CENTRAL_CROP = "central_crop"
    FIVE_CROPS_MEAN = "five_crops_mean"
    FIVE_CROPS_NEAREST = "five_crops_nearest"
    FIVE_CROPS_VOTING = "five_crops_voting"
    MULTI_SCALE = "multi_scale"

    @property
    def views(self) -> str:
        """The pre-processing: single, hard_resize, central_crop, five_crops or multi_scale."""
        return "five_crops" if self.value.startswith("five_crops") else self.value

    @property
    def merge(self) -> str:
        """The post-processing: ``mean``, ``nearest``, ``voting``, or ``""`` for one view."""
        if self.views == "five_crops":
            return self.value.removeprefix("five_crops_")
        return "mean" if self is QueryProcessing.MULTI_SCALE else ""

    @property
    def searched_rows(self) -> int:
        """Descriptors the index searches per query: one, or one per crop (nearest, voting)."""
        return FIVE_CROPS if self.merge in ("nearest", "voting") else 1

    @property
    def needs_database_size(self) -> bool:
        return self in (
            QueryProcessing.HARD_RESIZE,
            QueryProcessing.CENTRAL_CROP,
            QueryProcessing.FIVE_CROPS_MEAN,
            QueryProcessing.FIVE_CROPS_NEAREST,
            QueryProcessing.FIVE_CROPS_VOTING,
        )


DEFAULT_QUERY_PROCESSING = QueryProcessing.SINGLE


def one_vector(descriptor: np.ndarray) -> np.ndarray:
    """A query's one ``(D,)`` descriptor: itself, or its crops' rows averaged and re-normalised
    (what the classifier reads: the nearest and voting merges are retrieval's)."""
    if descriptor.ndim == 1:
        return descriptor
    mean = descriptor.mean(axis=0)
    return (mean / max(float(np.linalg.norm(mean)), 1e-12)).astype(np.float32)
