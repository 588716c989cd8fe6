"""A picture of a verification: the query beside a database image, inlier correspondences drawn
as lines, for the web page and for debugging a map."""

from __future__ import annotations

import cv2
import numpy as np

from services.common.images import encode_png


def draw_correspondences(
    query_rgb: np.ndarray,
    database_rgb: np.ndarray,
    query_points: np.ndarray,
    database_points: np.ndarray,
    height: int = 480,
    max_lines: int = 300,
) -> np.ndarray:
    """An RGB image, ``height`` pixels high, the query on the left and the database image on the
    right (each scaled to ``height`` keeping its aspect), with a line per correspondence.

    Points are ``(x, y)`` pixels of the images as given (``Verification.query_points`` and
    ``database_points`` are). At most ``max_lines`` are drawn, evenly sampled, to stay legible.
    """
    scale_query = height / query_rgb.shape[0]
    scale_database = height / database_rgb.shape[0]
    left = cv2.resize(
        query_rgb, (max(1, round(query_rgb.shape[1] * scale_query)), height), interpolation=cv2.INTER_AREA
    )
    right = cv2.resize(
        database_rgb, (max(1, round(database_rgb.shape[1] * scale_database)), height), interpolation=cv2.INTER_AREA
    )
    canvas = np.ascontiguousarray(np.concatenate([left, right], axis=1))
    query_points = np.asarray(query_points, dtype=np.float64).reshape(-1, 2)
    database_points = np.asarray(database_points, dtype=np.float64).reshape(-1, 2)
    if len(query_points) > max_lines:
        chosen = np.linspace(0, len(query_points) - 1, max_lines).round().astype(int)
        query_points, database_points = query_points[chosen], database_points[chosen]
    # a fixed hue cycle tells neighbouring lines apart without randomness (same picture every time)
    hues = (np.arange(len(query_points)) * 37 % 180).astype(np.uint8)
    colours = cv2.cvtColor(
        np.stack([hues, np.full_like(hues, 255), np.full_like(hues, 255)], 1)[None], cv2.COLOR_HSV2RGB
    )[0]
    offset = left.shape[1]
    for (qx, qy), (dx, dy), colour in zip(query_points, database_points, colours):
        start = (int(round(qx * scale_query)), int(round(qy * scale_query)))
        end = (int(round(dx * scale_database)) + offset, int(round(dy * scale_database)))
        colour = tuple(int(c) for c in colour)
        cv2.line(canvas, start, end, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, start, 3, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, end, 3, colour, 1, cv2.LINE_AA)
    return canvas


def draw_verification_png(query_rgb: np.ndarray, database_rgb: np.ndarray, verification, height: int = 480) -> bytes:
    """PNG bytes of :func:`draw_correspondences` for a :class:`~services.rerank.reranker.Verification`."""
    return encode_png(
        draw_correspondences(query_rgb, database_rgb, verification.query_points, verification.database_points, height)
    )
