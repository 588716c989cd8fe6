"""Cameras, poses and pose errors in the COLMAP conventions.

* A pose is world-to-camera: ``x_cam = R @ x_world + t`` with ``R`` from the unit quaternion
  ``qvec = (qw, qx, qy, qz)``; the camera centre is ``c = -R^T t``.
* Camera axes: x right, y down, z forward (looking direction).
* Pixel coordinates: origin at the top-left *corner* of the image, so the centre of the
  top-left pixel is (0.5, 0.5) and ``u = fx * x / z + cx``. Scaling an image by ``s`` scales
  ``fx, fy, cx, cy`` by ``s`` exactly under this convention.

Everything here is float64 numpy; batched helpers take arrays with a leading batch axis.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.common.errors import InvalidInput, InvalidOption

ASPECT_TOLERANCE = 0.01  # relative: intrinsics of a camera whose frames are padded or cropped a little
PRINCIPAL_POINT_MARGIN = 0.5  # of the image's width (height) that the principal point may lie outside it

# COLMAP model name -> (parameter names). Distortion terms are accepted but ignored by the
# renderers (they draw an ideal pinhole); see Camera.ignores_distortion.
CAMERA_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
}
TWO_FOCAL_MODELS = ("PINHOLE", "OPENCV")  # fx, fy; the others one focal length f


# --------------------------------------------------------------------------- rotations


def quat_to_matrix(qvec) -> np.ndarray:
    """Rotation matrices from quaternions ``(w, x, y, z)``; accepts (4,) or (N, 4); normalises."""
    q = np.asarray(qvec, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    rot = np.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return rot.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quat(rot) -> np.ndarray:
    """Unit quaternions ``(w, x, y, z)`` with ``w >= 0`` from rotation matrices (3,3) or (N,3,3).

    Uses the eigenvector of the symmetric 4x4 matrix of Bar-Itzhack, which stays accurate for
    every rotation (no branch on the trace) and tolerates slightly non-orthogonal input.
    """
    m = np.asarray(rot, dtype=np.float64)
    single = m.ndim == 2
    m = m.reshape(-1, 3, 3)
    m00, m01, m02 = m[:, 0, 0], m[:, 0, 1], m[:, 0, 2]
    m10, m11, m12 = m[:, 1, 0], m[:, 1, 1], m[:, 1, 2]
    m20, m21, m22 = m[:, 2, 0], m[:, 2, 1], m[:, 2, 2]
    k = (
        np.stack(
            [
                np.stack([m00 - m11 - m22, m10 + m01, m20 + m02, m21 - m12], -1),
                np.stack([m10 + m01, m11 - m00 - m22, m21 + m12, m02 - m20], -1),
                np.stack([m20 + m02, m21 + m12, m22 - m00 - m11, m10 - m01], -1),
                np.stack([m21 - m12, m02 - m20, m10 - m01, m00 + m11 + m22], -1),
            ],
            axis=1,
        )
        / 3.0
    )
    _, vectors = np.linalg.eigh(k)
    xyzw = vectors[:, :, -1]  # eigenvector of the largest eigenvalue
    q = np.concatenate([xyzw[:, 3:4], xyzw[:, :3]], axis=1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q[0] if single else q


def axis_angle_to_matrix(axes, angles_rad) -> np.ndarray:
    """Rodrigues: rotations by ``angles_rad`` (N,) about unit ``axes`` (N, 3)."""
    axes = np.asarray(axes, dtype=np.float64)
    axes = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = np.asarray(angles_rad, dtype=np.float64)[..., None, None]
    x, y, z = np.moveaxis(axes, -1, 0)
    zero = np.zeros_like(x)
    skew = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(axes.shape[:-1] + (3, 3))
    eye = np.broadcast_to(np.eye(3), skew.shape)
    return eye + np.sin(angles) * skew + (1 - np.cos(angles)) * (skew @ skew)


def rotation_angle_deg(rot_a, rot_b) -> np.ndarray:
    """Angle of the relative rotation ``R_a R_b^T`` in degrees; broadcasts over batches."""
    rel = np.asarray(rot_a) @ np.swapaxes(np.asarray(rot_b), -1, -2)
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def random_unit_vectors(rng: np.random.Generator, count: int) -> np.ndarray:
    """Directions uniform on the sphere (normalised Gaussians)."""
    vectors = rng.normal(size=(count, 3))
    return vectors / np.linalg.norm(vectors, axis=1, keepdims=True)


# --------------------------------------------------------------------------- camera


@dataclass(frozen=True)
class Camera:
    """A COLMAP camera: ``model`` name, image ``width`` x ``height`` in pixels, ``params`` in
    COLMAP order (see :data:`CAMERA_MODELS`)."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def __post_init__(self):
        if self.model not in CAMERA_MODELS:
            raise InvalidInput(f"camera model {self.model!r} is not supported; use one of {sorted(CAMERA_MODELS)}")
        expected = len(CAMERA_MODELS[self.model])
        if len(self.params) != expected:
            raise InvalidInput(
                f"camera model {self.model} takes {expected} parameters "
                f"({', '.join(CAMERA_MODELS[self.model])}); got {len(self.params)}"
            )
        if self.width < 1 or self.height < 1:
            raise InvalidInput(f"camera size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "params", tuple(float(p) for p in self.params))
        if self.fx <= 0 or self.fy <= 0:
            raise InvalidInput(f"focal length must be positive, got fx={self.fx}, fy={self.fy}")

    @classmethod
    def from_dict(cls, intrinsics: dict) -> Camera:
        """From the intrinsics a request, a CSV or a report spells out (``model``, ``width``,
        ``height``, ``params``; other keys, such as where they came from, are not the camera's)."""
        return cls(
            intrinsics["model"], int(intrinsics["width"]), int(intrinsics["height"]), tuple(intrinsics["params"])
        )

    def to_dict(self) -> dict:
        """The intrinsics as a request gives them (what :meth:`from_dict` reads)."""
        return {"model": self.model, "width": self.width, "height": self.height, "params": list(self.params)}

    @classmethod
    def from_colmap_line(cls, line: str) -> Camera:
        """Parse a ``cameras.txt`` line ``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`` (id dropped)."""
        fields = line.split()
        if len(fields) < 5:
            raise InvalidInput(f"not a COLMAP camera line: {line!r}")
        return cls(fields[1], int(fields[2]), int(fields[3]), tuple(float(v) for v in fields[4:]))

    @classmethod
    def pinhole(
        cls,
        width: int,
        height: int,
        fx: float,
        fy: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
    ) -> Camera:
        """A PINHOLE camera; the principal point defaults to the image centre."""
        return cls(
            "PINHOLE",
            width,
            height,
            (fx, fx if fy is None else fy, width / 2 if cx is None else cx, height / 2 if cy is None else cy),
        )

    @property
    def fx(self) -> float:
        return self.params[0]

    @property
    def fy(self) -> float:
        return self.params[1] if self.model in TWO_FOCAL_MODELS else self.params[0]

    @property
    def cx(self) -> float:
        return self.params[2] if self.model in TWO_FOCAL_MODELS else self.params[1]

    @property
    def cy(self) -> float:
        return self.params[3] if self.model in TWO_FOCAL_MODELS else self.params[2]

    @property
    def ignores_distortion(self) -> bool:
        """True when the model has distortion terms, which the renderers do not apply: a
        rendering of such a camera is the ideal pinhole view, off by the (usually small)
        distortion near the borders."""
        return self.model in ("SIMPLE_RADIAL", "RADIAL", "OPENCV")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    def resized(self, width: int, height: int) -> Camera:
        """The same camera for the image resized to ``width`` x ``height``: focal lengths and
        principal point scaled per axis (the sides round separately, so the two factors differ
        a little), in the model's two-focal form (PINHOLE, or OPENCV where the model has
        distortion), whose terms are kept: they act on normalised coordinates, which resizing
        does not change. Dropping them put a corner pixel of a half-size photo 74 px from where
        its OPENCV intrinsics place it, past PnP's RANSAC threshold."""
        sx, sy = width / self.width, height / self.height
        scaled = (self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy)
        distortion = self.params[4 if self.model in TWO_FOCAL_MODELS else 3 :]
        if not any(distortion):
            return Camera("PINHOLE", int(width), int(height), scaled)
        k1, k2, p1, p2 = (*distortion, 0.0, 0.0, 0.0, 0.0)[:4]
        return Camera("OPENCV", int(width), int(height), (*scaled, k1, k2, p1, p2))

    def check_describes(self, width: int, height: int) -> None:
        """:class:`InvalidOption` unless these intrinsics can be those of a ``width`` x
        ``height`` image, scaled: the aspect ratios agree within 1 % and the principal point lies
        within half the image of it. A portrait photo given a landscape sensor's intrinsics would
        otherwise be stretched to fit, without a word."""
        # a resize rounds (or floors) each side on its own, up to a pixel: w H - h W stays within
        # W + H; beyond that a relative 1 % (a 1920x1088 codec frame of a 1920x1080 camera)
        rounded = abs(width * self.height - height * self.width) <= self.width + self.height
        if not (
            rounded or abs(width / height - self.width / self.height) <= ASPECT_TOLERANCE * self.width / self.height
        ):
            turned = " (turned: give the width and height of the image as sent, after its EXIF orientation)"
            swapped = abs(width / height - self.height / self.width) <= ASPECT_TOLERANCE * self.height / self.width
            raise InvalidOption(
                f"the intrinsics describe a {self.width}x{self.height} image and the photo is {width}x{height}"
                f"{turned if swapped else ''}: the aspect ratios differ, so they are not this photo's camera"
            )
        # a lens-shifted or cropped camera's principal point may leave the centre, but one more than
        # half the image outside it is no camera of this photo (another image's numbers, swapped
        # parameters): cx, cy = 5000, -3000 for a 320x240 photo had cost the pose with a reason
        # about PnP's sigma
        margin = PRINCIPAL_POINT_MARGIN
        if not (-margin * self.width <= self.cx <= (1 + margin) * self.width) or not (
            -margin * self.height <= self.cy <= (1 + margin) * self.height
        ):
            raise InvalidOption(
                f"the intrinsics' principal point ({self.cx:g}, {self.cy:g}) is more than half the image "
                f"outside their {self.width}x{self.height} image: they are not this photo's camera"
            )

    def scaled_to(self, long_side: int) -> Camera:
        """The camera resized so that its longer side is ``long_side`` pixels, aspect kept."""
        factor = long_side / max(self.width, self.height)
        return self.resized(max(1, round(self.width * factor)), max(1, round(self.height * factor)))

    def project(self, points_cam) -> np.ndarray:
        """Pixel coordinates (N, 2) of camera-frame points (N, 3) (ideal pinhole)."""
        p = np.asarray(points_cam, dtype=np.float64)
        return np.stack([self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy], axis=1)


# --------------------------------------------------------------------------- pose


@dataclass(frozen=True)
class Pose:
    """World-to-camera pose: unit quaternion ``qvec = (qw, qx, qy, qz)`` and ``tvec``."""

    qvec: tuple[float, float, float, float]
    tvec: tuple[float, float, float]

    def __post_init__(self):
        q = np.asarray(self.qvec, dtype=np.float64)
        t = np.asarray(self.tvec, dtype=np.float64)
        if q.shape != (4,) or t.shape != (3,) or not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
            raise InvalidInput(f"a pose needs 4 finite quaternion and 3 finite translation values, got {q}, {t}")
        norm = np.linalg.norm(q)
        if norm < 1e-9:
            raise InvalidInput("the pose quaternion is zero")
        q = q / norm
        if q[0] < 0:  # q and -q are the same rotation; keep one representative
            q = -q
        object.__setattr__(self, "qvec", tuple(float(v) for v in q))
        object.__setattr__(self, "tvec", tuple(float(v) for v in t))

    @classmethod
    def from_rt(cls, rotation, translation) -> Pose:
        return cls(tuple(matrix_to_quat(rotation)), tuple(np.asarray(translation, dtype=np.float64)))

    @classmethod
    def from_center(cls, rotation, center) -> Pose:
        """Pose from the world-to-camera rotation and the camera centre in world coordinates."""
        rotation = np.asarray(rotation, dtype=np.float64)
        return cls.from_rt(rotation, -rotation @ np.asarray(center, dtype=np.float64))

    @classmethod
    def from_colmap_line(cls, line: str) -> tuple[int, Pose, int, str]:
        """Parse an ``images.txt`` pose line: returns (image id, pose, camera id, name)."""
        fields = line.split()
        if len(fields) < 10:
            raise InvalidInput(f"not a COLMAP image line: {line!r}")
        values = [float(v) for v in fields[1:8]]
        return int(fields[0]), cls(tuple(values[:4]), tuple(values[4:])), int(fields[8]), " ".join(fields[9:])

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 0.0, 1.0)) -> Pose:
        """Camera at ``eye`` looking at ``target``, image "up" as close to world ``up`` as
        possible (camera y axis points down, away from ``up``)."""
        eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
        forward = target - eye
        if np.linalg.norm(forward) < 1e-12:
            raise InvalidInput("look_at needs distinct eye and target points")
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, up)
        if np.linalg.norm(right) < 1e-9:  # looking along the up axis: any right vector works
            right = np.cross(forward, np.roll(up, 1))
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        return cls.from_center(np.stack([right, down, forward]), eye)

    @property
    def R(self) -> np.ndarray:
        return quat_to_matrix(self.qvec)

    @property
    def t(self) -> np.ndarray:
        return np.asarray(self.tvec, dtype=np.float64)

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def matrix(self) -> np.ndarray:
        """4x4 world-to-camera matrix."""
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = self.R, self.t
        return out

    def inverse(self) -> Pose:
        """Camera-to-world as a pose (maps camera coordinates to world coordinates)."""
        return Pose.from_rt(self.R.T, self.center)

    def compose(self, other: Pose) -> Pose:
        """``self ∘ other``: apply ``other`` first, then ``self``."""
        return Pose.from_rt(self.R @ other.R, self.R @ other.t + self.t)

    def transform(self, points_world) -> np.ndarray:
        """World points (N, 3) into this camera's frame."""
        return np.asarray(points_world, dtype=np.float64) @ self.R.T + self.t

    def project(self, camera: Camera, points_world) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) and depths (N,) of world points seen from this pose."""
        cam = self.transform(points_world)
        return camera.project(cam), cam[:, 2]

    def moved(self, center_offset, rotation_delta=None) -> Pose:
        """This camera moved by ``center_offset`` (world frame) and turned about its own
        centre by the camera-frame rotation ``rotation_delta`` (3x3)."""
        rot = self.R if rotation_delta is None else np.asarray(rotation_delta) @ self.R
        return Pose.from_center(rot, self.center + np.asarray(center_offset, dtype=np.float64))

    def offset(self, rng: np.random.Generator, translation: float, rotation_deg: float) -> Pose:
        """A pose exactly ``translation`` away (random direction) and ``rotation_deg`` turned
        (random axis, about the camera centre): the controlled initial errors of experiments."""
        direction = random_unit_vectors(rng, 1)[0]
        delta = axis_angle_to_matrix(random_unit_vectors(rng, 1), np.radians([rotation_deg]))[0]
        return self.moved(direction * translation, delta)

    def to_dict(self) -> dict:
        return {"qvec": list(self.qvec), "tvec": list(self.tvec), "center": self.center.tolist()}


def pose_errors(estimate: Pose, truth: Pose) -> tuple[float, float]:
    """(translation error, rotation error in degrees): the distance between camera centres in
    scene units and the angle of the relative rotation, the metrics of the localization
    literature."""
    return (float(np.linalg.norm(estimate.center - truth.center)), float(rotation_angle_deg(estimate.R, truth.R)))


def horizontal_basis(up: Sequence[float]) -> np.ndarray:
    """Rows (e1, e2, up): two horizontal unit vectors and the unit ``up`` axis, right-handed."""
    up = np.asarray(up, dtype=np.float64)
    norm = np.linalg.norm(up)
    if norm < 1e-12:
        raise InvalidInput("the up axis must be a non-zero vector")
    up = up / norm
    helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(up, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    return np.stack([e1, e2, up])
