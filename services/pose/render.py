"""Offscreen, batched rendering of scene models with moderngl on EGL (Mesa llvmpipe on a CPU).

Two scene kinds share one interface, :meth:`Scene.render`:

* :class:`MeshScene`: textured / vertex-coloured / flat-coloured triangle meshes (``.obj`` with
  ``.mtl`` and textures, ``.glb``/``.gltf``, ``.ply``), drawn unlit (albedo only): MCLoc compares
  feature maps, and lighting would only add a domain gap the features must ignore.
* :class:`PointCloudScene`: coloured points (a COLMAP ``points3D.txt`` or a face-less ``.ply``)
  drawn as round splats whose size is a world-space radius projected with the focal length.

A batch of poses is drawn into one tiled framebuffer and read back once (faster than one
read-back per view on llvmpipe). The projection flips y so that OpenGL's bottom-up read-back
comes out top row first; that also reverses the triangle winding, which does not matter
because face culling is off (scanned meshes are rarely closed or consistently wound). Depth is
written by the fragment shader as the camera-frame z into a float attachment, so it reads back
linear and exact instead of as the non-linear depth buffer. Depth 0 means "nothing drawn".

Vertices are stored relative to the scene's bounding-box centre (float32 on the GPU would
lose centimetres at UTM-sized coordinates); poses are re-expressed in that frame in float64.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from services.common.config import Settings
from services.common.errors import InvalidInput, MapFormatError, VlocError
from services.common.geometry import Camera, Pose
from services.pose.colmap import read_colmap_points

log = logging.getLogger("vloc.pose")
# The EGL/Mesa libraries the renderer needs; named in the error a user sees when they are absent.
DEBIAN_PACKAGES = "libegl1 libgl1-mesa-dri libegl-mesa0"
# Mesa's CPU rasterizers, by the GL_RENDERER names they report; VLOC_DEVICE=cuda refuses them
SOFTWARE_RENDERERS = ("llvmpipe", "softpipe", "swrast", "software rasterizer")
MAX_FRAMEBUFFER_SIDE = 8192  # well below llvmpipe's 16384 limit; keeps one read-back ~100 MB max


class RendererUnavailable(VlocError):
    """No OpenGL context could be created (missing EGL/Mesa libraries or moderngl)."""

    code = "renderer_unavailable"
    http_status = 500
    grpc_status = "FAILED_PRECONDITION"


@dataclass
class RenderBatch:
    """``color``: (N, H, W, 3) uint8; ``depth``: (N, H, W) float32 camera z, 0 where empty."""

    color: np.ndarray
    depth: np.ndarray | None


_context_lock = threading.Lock()
_context = None
# An EGL context can be current in one thread at a time, and requests arrive on varying
# threads: every GL call runs inside gl_current(), which makes the context current for the
# calling thread (one thread at a time) and releases it afterwards.
_gl_lock = threading.RLock()
_gl_depth = threading.local()


def gl_context():
    """The process-wide headless OpenGL context (created on first use)."""
    global _context
    with _context_lock:
        if _context is None:
            try:
                import moderngl
            except ImportError as exc:
                raise RendererUnavailable(
                    "the pose renderer needs the PyPI package 'moderngl' (pip install moderngl)"
                ) from exc
            try:
                # EGL device 0 unless GLCONTEXT_DEVICE_INDEX names another (read by glcontext)
                context = moderngl.create_context(standalone=True, backend="egl", require=330)
            except Exception as exc:  # moderngl raises plain Exception subclasses from glcontext
                raise RendererUnavailable(
                    f"cannot create a headless OpenGL context through EGL ({exc}). Install the Mesa "
                    f"EGL libraries: apt-get install -y {DEBIAN_PACKAGES}"
                ) from exc
            renderer = context.info["GL_RENDERER"]
            device = Settings().device
            if device != "cpu" and is_software_renderer(renderer):
                context.release()
                raise RendererUnavailable(
                    f"VLOC_DEVICE={device}, but the EGL device OpenGL opened is the software renderer "
                    f"{renderer!r}: install the GPU driver's EGL library (NVIDIA: libnvidia-egl, listed in "
                    "/usr/share/glvnd/egl_vendor.d), pick its EGL device with GLCONTEXT_DEVICE_INDEX, or "
                    "use VLOC_DEVICE=cpu"
                )
            log.info("pose renderer: OpenGL on %s", renderer)
            context.__exit__(None, None, None)  # not current anywhere until gl_current()
            _context = context
        return _context


def is_software_renderer(gl_renderer: str) -> bool:
    """Whether a GL_RENDERER string is one of Mesa's CPU rasterizers."""
    return any(name in gl_renderer.lower() for name in SOFTWARE_RENDERERS)


def gl_renderer() -> str:
    """The GL_RENDERER of the process's context (``llvmpipe (LLVM ...)`` on a CPU)."""
    return gl_context().info["GL_RENDERER"]


@contextlib.contextmanager
def gl_current():
    """The GL context, current on this thread for the duration of the block (re-entrant)."""
    ctx = gl_context()
    with _gl_lock:
        depth = getattr(_gl_depth, "value", 0)
        _gl_depth.value = depth + 1
        try:
            if depth == 0:
                with ctx:
                    yield ctx
            else:
                yield ctx
        finally:
            _gl_depth.value = depth


def _projection(camera: Camera, near: float, far: float) -> np.ndarray:
    """OpenGL clip matrix for a COLMAP pinhole camera (x right, y down, z forward).

    u = fx x/z + cx maps to x_ndc = 2u/W - 1, and v to y_ndc = 2v/H - 1 (y not negated: the
    image's top row lands on the framebuffer's first row, which read-back returns first).
    """
    w, h = camera.width, camera.height
    proj = np.zeros((4, 4))
    proj[0, 0] = 2 * camera.fx / w
    proj[0, 2] = 2 * camera.cx / w - 1
    proj[1, 1] = 2 * camera.fy / h
    proj[1, 2] = 2 * camera.cy / h - 1
    proj[2, 2] = (far + near) / (far - near)
    proj[2, 3] = -2 * far * near / (far - near)
    proj[3, 2] = 1
    return proj


def _as_rt(poses) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(poses, Pose):
        poses = [poses]
    if isinstance(poses, tuple) and len(poses) == 2 and isinstance(poses[0], np.ndarray):
        rotations, translations = poses
    else:
        rotations = np.stack([p.R for p in poses])
        translations = np.stack([p.t for p in poses])
    rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3)
    translations = np.asarray(translations, dtype=np.float64).reshape(-1, 3)
    if len(rotations) != len(translations) or len(rotations) == 0:
        raise InvalidInput("render needs at least one pose and as many rotations as translations")
    return rotations, translations


class Scene:
    """A renderable scene model. Subclasses set ``_program``/``_draw`` and the geometry."""

    kind = "scene"

    def __init__(self, points: np.ndarray, up: Sequence[float]):
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if len(points) == 0 or not np.all(np.isfinite(points)):
            raise MapFormatError("the scene model has no (finite) vertices")
        self.bounds = np.stack([points.min(0), points.max(0)])
        self.origin = self.bounds.mean(0)  # GPU coordinates are relative to this point
        self.extent = float(np.linalg.norm(self.bounds[1] - self.bounds[0]))
        self.up = tuple(float(v) for v in up)
        self._ctx = gl_context()
        self._framebuffers: dict[tuple[int, int], object] = {}

    # subclasses draw the geometry for one view with the uniforms already set
    def _draw(self, world_to_camera: np.ndarray, camera: Camera) -> None:
        raise NotImplementedError

    def _framebuffer(self, width: int, height: int):
        key = (width, height)
        fbo = self._framebuffers.get(key)
        if fbo is None:
            if len(self._framebuffers) >= 4:  # schedules use a handful of sizes; drop the oldest
                oldest = next(iter(self._framebuffers))
                self._framebuffers.pop(oldest).release()
            ctx = self._ctx
            fbo = ctx.framebuffer(
                color_attachments=[
                    ctx.renderbuffer((width, height), 4),
                    ctx.renderbuffer((width, height), 1, dtype="f4"),
                ],
                depth_attachment=ctx.depth_renderbuffer((width, height)),
            )
            self._framebuffers[key] = fbo
        return fbo

    def near_far(self, camera_centers: np.ndarray) -> tuple[float, float]:
        """Clip planes that cannot cut the scene: far beyond the farthest corner of the
        bounding box, near small compared with the scene (relative depth precision only
        matters for the depth test, and a float32 colour attachment keeps the exact depth)."""
        corners = np.array(np.meshgrid(*self.bounds.T)).reshape(3, -1).T
        farthest = np.linalg.norm(corners[None] - camera_centers[:, None], axis=-1).max()
        return max(self.extent, 1e-6) * 1e-4, float(farthest) * 1.5 + 1e-6

    def render(self, camera: Camera, poses, depth: bool = False) -> RenderBatch:
        """Render views at ``poses`` (a :class:`Pose`, a list of them, or a tuple of arrays
        ``(rotations (N,3,3), translations (N,3))`` world-to-camera) with ``camera``."""
        rotations, translations = _as_rt(poses)
        width, height = camera.width, camera.height
        if width > MAX_FRAMEBUFFER_SIDE or height > MAX_FRAMEBUFFER_SIDE:
            raise InvalidInput(f"render size {width}x{height} exceeds {MAX_FRAMEBUFFER_SIDE} pixels")
        count = len(rotations)
        columns = max(1, min(count, MAX_FRAMEBUFFER_SIDE // width))
        rows_per_sheet = max(1, MAX_FRAMEBUFFER_SIDE // height)
        # express poses relative to the GPU origin: R x + t = R (x - o) + (R o + t)
        shifted = translations + rotations @ self.origin
        centers = -np.einsum("nji,nj->ni", rotations, translations)
        near, far = self.near_far(centers)
        proj = _projection(camera, near, far)
        colors = np.empty((count, height, width, 3), dtype=np.uint8)
        depths = np.empty((count, height, width), dtype=np.float32) if depth else None
        ctx = self._ctx
        with gl_current():
            for start in range(0, count, columns * rows_per_sheet):
                sheet = range(start, min(count, start + columns * rows_per_sheet))
                rows = -(-len(sheet) // columns)
                cols = min(columns, len(sheet))
                fbo = self._framebuffer(cols * width, rows * height)
                fbo.use()
                fbo.viewport = (0, 0, cols * width, rows * height)
                fbo.scissor = None
                fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
                ctx.enable(ctx.DEPTH_TEST)
                ctx.disable(ctx.CULL_FACE)
                for slot, index in enumerate(sheet):
                    world_to_camera = np.eye(4)
                    world_to_camera[:3, :3] = rotations[index]
                    world_to_camera[:3, 3] = shifted[index]
                    tile = ((slot % cols) * width, (slot // cols) * height, width, height)
                    # the scissor keeps splats that straddle a tile edge out of the neighbour tile
                    fbo.viewport = fbo.scissor = tile
                    self._set_view(world_to_camera, proj, camera)
                    self._draw(world_to_camera, camera)
                fbo.viewport = (0, 0, cols * width, rows * height)
                fbo.scissor = None
                rgba = np.frombuffer(fbo.read(components=4, attachment=0), dtype=np.uint8)
                rgba = rgba.reshape(rows, height, cols, width, 4).transpose(0, 2, 1, 3, 4)
                rgba = rgba.reshape(rows * cols, height, width, 4)[: len(sheet)]
                colors[sheet.start : sheet.stop] = rgba[..., :3]
                if depth:
                    z = np.frombuffer(fbo.read(components=1, attachment=1, dtype="f4"), dtype=np.float32)
                    z = z.reshape(rows, height, cols, width).transpose(0, 2, 1, 3)
                    depths[sheet.start : sheet.stop] = z.reshape(rows * cols, height, width)[: len(sheet)]
        return RenderBatch(colors, depths)

    def _set_view(self, world_to_camera: np.ndarray, proj: np.ndarray, camera: Camera) -> None:
        # GLSL matrices are column-major: upload the transpose of the row-major numpy matrix
        self._program["world_to_camera"].write(world_to_camera.T.astype("f4").tobytes())
        self._program["projection"].write(proj.T.astype("f4").tobytes())


# --------------------------------------------------------------------------- meshes

_MESH_VERTEX_SHADER = """
#version 330
uniform mat4 world_to_camera;
uniform mat4 projection;
in vec3 in_position;
in vec2 in_uv;
in vec3 in_color;
out vec2 uv;
out vec3 color;
out float camera_z;
void main() {
    vec4 p = world_to_camera * vec4(in_position, 1.0);
    camera_z = p.z;
    uv = in_uv;
    color = in_color;
    gl_Position = projection * p;
}
"""

_MESH_FRAGMENT_SHADER = """
#version 330
uniform sampler2D texture0;
uniform bool use_texture;
uniform vec4 base_color;
in vec2 uv;
in vec3 color;
in float camera_z;
layout(location = 0) out vec4 out_color;
layout(location = 1) out float out_depth;
void main() {
    vec4 c = base_color * (use_texture ? texture(texture0, uv) : vec4(color, 1.0));
    if (c.a < 0.5) discard;  // alpha-masked leaves, fences: cut out rather than blended
    out_color = vec4(c.rgb, 1.0);
    out_depth = camera_z;
}
"""


@dataclass
class MeshPart:
    """One draw call: triangles with either a texture (``uv`` + ``texture``) or per-vertex
    colours, times a constant ``base_color`` (RGBA in [0, 1])."""

    vertices: np.ndarray  # (V, 3) float world coordinates
    faces: np.ndarray  # (F, 3) int
    uv: np.ndarray | None = None  # (V, 2), OpenGL convention: v = 0 at the image bottom
    texture: np.ndarray | None = None  # (H, W, 3|4) uint8, top row first
    vertex_colors: np.ndarray | None = None  # (V, 3) float in [0, 1]
    base_color: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)


class MeshScene(Scene):
    kind = "mesh"

    def __init__(self, parts: Sequence[MeshPart], up: Sequence[float] = (0.0, 0.0, 1.0)):
        parts = [p for p in parts if len(p.faces)]
        if not parts:
            raise MapFormatError("the mesh has no triangles")
        super().__init__(np.concatenate([p.vertices for p in parts]), up)
        self.parts = parts
        self.triangle_count = int(sum(len(p.faces) for p in parts))
        with gl_current() as ctx:
            self._program = ctx.program(vertex_shader=_MESH_VERTEX_SHADER, fragment_shader=_MESH_FRAGMENT_SHADER)
            self._vaos = []
            for part in parts:
                # de-index: per-corner attributes keep the upload and the shader trivial
                corners = np.asarray(part.faces, dtype=np.int64).reshape(-1)
                position = (np.asarray(part.vertices, dtype=np.float64)[corners] - self.origin).astype("f4")
                uv = np.zeros((len(corners), 2), "f4") if part.uv is None else np.asarray(part.uv, "f4")[corners]
                color = (
                    np.ones((len(corners), 3), "f4")
                    if part.vertex_colors is None
                    else np.asarray(part.vertex_colors, "f4")[corners, :3]
                )
                data = np.concatenate([position, uv, color], axis=1).astype("f4")
                vbo = ctx.buffer(data.tobytes())
                vao = ctx.vertex_array(self._program, [(vbo, "3f 2f 3f", "in_position", "in_uv", "in_color")])
                texture = None
                if part.texture is not None and part.uv is not None:
                    image = np.ascontiguousarray(
                        np.asarray(part.texture, dtype=np.uint8)[::-1]
                    )  # v=0 is the bottom row
                    channels = image.shape[2] if image.ndim == 3 else 1
                    texture = ctx.texture((image.shape[1], image.shape[0]), channels, image.tobytes(), alignment=1)
                    texture.build_mipmaps()  # far views minify a lot; mipmaps avoid texture aliasing
                    texture.filter = (ctx.LINEAR_MIPMAP_LINEAR, ctx.LINEAR)
                    texture.repeat_x = texture.repeat_y = True
                self._vaos.append((vao, texture, tuple(part.base_color)))

    def _draw(self, world_to_camera: np.ndarray, camera: Camera) -> None:
        for vao, texture, base_color in self._vaos:
            self._program["use_texture"].value = texture is not None
            self._program["base_color"].value = base_color
            if texture is not None:
                texture.use(0)
                self._program["texture0"].value = 0
            vao.render()


# --------------------------------------------------------------------------- point clouds

_POINT_VERTEX_SHADER = """
#version 330
uniform mat4 world_to_camera;
uniform mat4 projection;
uniform float focal_px;
uniform float radius;
uniform float max_size_px;
in vec3 in_position;
in vec3 in_color;
out vec3 color;
out float camera_z;
out float size_px;
void main() {
    vec4 p = world_to_camera * vec4(in_position, 1.0);
    camera_z = p.z;
    color = in_color;
    gl_Position = projection * p;
    size_px = clamp(2.0 * focal_px * radius / max(p.z, 1e-6), 1.0, max_size_px);
    gl_PointSize = size_px;
}
"""

_POINT_FRAGMENT_SHADER = """
#version 330
in vec3 color;
in float camera_z;
in float size_px;
layout(location = 0) out vec4 out_color;
layout(location = 1) out float out_depth;
void main() {
    vec2 d = gl_PointCoord * 2.0 - 1.0;
    // round splats; a splat of a pixel or two stays square, or its one pixel centre could
    // fall outside the disc and the point would vanish
    if (size_px > 2.5 && dot(d, d) > 1.0) discard;
    out_color = vec4(color, 1.0);
    out_depth = camera_z;
}
"""


def nearest_neighbour_distances(points: np.ndarray, sample: int = 4000, seed: int = 0) -> np.ndarray:
    """Distance from (a sample of) the points to their nearest other point, brute force in
    chunks (no scipy): enough to pick a splat size."""
    points = np.asarray(points, dtype=np.float64)
    rng = np.random.default_rng(seed)
    queries = points if len(points) <= sample else points[rng.choice(len(points), sample, replace=False)]
    out = np.empty(len(queries))
    for start in range(0, len(queries), 256):
        chunk = queries[start : start + 256]
        d2 = ((chunk[:, None, :] - points[None]) ** 2).sum(-1)
        d2[d2 == 0] = np.inf  # the point itself (and exact duplicates)
        out[start : start + 256] = np.sqrt(d2.min(1))
    return out[np.isfinite(out)]


class PointCloudScene(Scene):
    """Coloured points drawn as round splats of world radius ``radius`` (default: the median
    nearest-neighbour distance, so neighbouring splats just touch), at most ``max_size_px``
    pixels wide."""

    kind = "points"

    def __init__(
        self,
        points: np.ndarray,
        colors: np.ndarray,
        radius: float | None = None,
        up: Sequence[float] = (0.0, 0.0, 1.0),
        max_size_px: float = 64.0,
    ):
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        colors = np.asarray(colors)
        if colors.shape != points.shape:
            raise MapFormatError(f"{len(points)} points but colours of shape {colors.shape}")
        super().__init__(points, up)
        if radius is None:
            distances = nearest_neighbour_distances(points)
            radius = float(np.median(distances)) if len(distances) else 0.01 * self.extent
        if not radius > 0:
            raise InvalidInput(f"splat radius must be positive, got {radius}")
        self.radius = float(radius)
        self.max_size_px = float(max_size_px)
        self.points = points
        self.colors = colors
        colors01 = colors.astype("f4") / 255.0 if colors.dtype == np.uint8 else colors.astype("f4")
        with gl_current() as ctx:
            self._program = ctx.program(vertex_shader=_POINT_VERTEX_SHADER, fragment_shader=_POINT_FRAGMENT_SHADER)
            data = np.concatenate([(points - self.origin).astype("f4"), colors01], axis=1).astype("f4")
            self._vao = ctx.vertex_array(
                self._program, [(ctx.buffer(data.tobytes()), "3f 3f", "in_position", "in_color")]
            )

    def _draw(self, world_to_camera: np.ndarray, camera: Camera) -> None:
        self._ctx.enable(self._ctx.PROGRAM_POINT_SIZE)
        self._program["focal_px"].value = float(np.sqrt(camera.fx * camera.fy))
        self._program["radius"].value = self.radius
        self._program["max_size_px"].value = self.max_size_px
        self._vao.render(mode=self._ctx.POINTS)


# --------------------------------------------------------------------------- loading


def _image_array(image) -> np.ndarray | None:
    if image is None:
        return None
    if not isinstance(image, Image.Image):
        return np.asarray(image, dtype=np.uint8)
    mode = "RGBA" if ("A" in image.getbands() or image.mode == "P" and "transparency" in image.info) else "RGB"
    return np.asarray(image.convert(mode), dtype=np.uint8)


def _color01(value) -> tuple[float, float, float, float]:
    if value is None:
        return (1.0, 1.0, 1.0, 1.0)
    raw = np.asarray(value).reshape(-1)
    c = raw.astype(np.float64)
    if raw.dtype.kind in "ui":  # trimesh stores material colours as 0-255 integers
        c = c / 255.0
    if len(c) == 3:
        c = np.append(c, 1.0)
    return tuple(float(v) for v in c[:4])


def _part_from_trimesh(mesh, transform: np.ndarray) -> MeshPart:
    vertices = np.asarray(mesh.vertices, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]
    faces = np.asarray(mesh.faces, dtype=np.int64)
    visual = mesh.visual
    if visual.kind == "texture" and getattr(visual, "uv", None) is not None:
        material = visual.material
        image = getattr(material, "baseColorTexture", None) or getattr(material, "image", None)
        factor = getattr(material, "baseColorFactor", None)
        if factor is None:
            factor = getattr(material, "diffuse", None)
            if image is not None:
                factor = None  # OBJ: the texture is the colour (Kd usually repeats it as white or grey)
        return MeshPart(
            vertices,
            faces,
            uv=np.asarray(visual.uv, dtype=np.float64),
            texture=_image_array(image),
            base_color=_color01(factor),
        )
    if visual.kind == "texture":  # a material without UVs: its flat colour
        material = visual.material
        factor = getattr(material, "baseColorFactor", None)
        return MeshPart(
            vertices, faces, base_color=_color01(factor if factor is not None else getattr(material, "diffuse", None))
        )
    if visual.kind in ("vertex", "face"):
        colors = np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
        return MeshPart(vertices, faces, vertex_colors=colors)
    return MeshPart(vertices, faces, vertex_colors=np.full((len(vertices), 3), 0.7))


def load_scene(path: str | Path, up: Sequence[float] | None = None, splat_radius: float | None = None) -> Scene:
    """Load a scene model for rendering.

    * ``points3D.txt`` (COLMAP text) or a ``.ply`` without faces: a :class:`PointCloudScene`.
    * ``.obj`` (+ ``.mtl`` and textures), ``.glb``/``.gltf``, ``.ply`` with faces: a :class:`MeshScene`.

    ``up`` is the world up axis used to tell vertical from horizontal noise; it defaults to +y
    for glTF (the format's convention) and +z otherwise (COLMAP-style and geo-registered maps).
    """
    path = Path(path)
    if not path.is_file():
        raise MapFormatError(f"scene model {path} does not exist")
    suffix = path.suffix.lower()
    default_up = (0.0, 1.0, 0.0) if suffix in (".glb", ".gltf") else (0.0, 0.0, 1.0)
    up = default_up if up is None else up
    if suffix == ".txt":
        _, xyz, rgb = read_colmap_points(path)
        return PointCloudScene(xyz, rgb, radius=splat_radius, up=up)
    if suffix not in (".obj", ".glb", ".gltf", ".ply"):
        raise MapFormatError(f"unsupported scene model {path.name}: use .obj, .glb, .gltf, .ply or points3D.txt")
    try:
        import trimesh
    except ImportError as exc:
        raise RendererUnavailable("loading meshes needs the PyPI package 'trimesh' (pip install trimesh)") from exc
    try:
        loaded = trimesh.load(str(path), process=False, force="scene")
    except Exception as exc:  # trimesh raises many types for malformed files
        raise MapFormatError(f"cannot read the scene model {path.name}: {exc}") from exc
    parts, clouds = [], []
    for node in loaded.graph.nodes_geometry:
        transform, name = loaded.graph[node]
        geometry = loaded.geometry[name]
        if isinstance(geometry, trimesh.PointCloud):
            pts = np.asarray(geometry.vertices) @ transform[:3, :3].T + transform[:3, 3]
            colors = getattr(geometry, "colors", None)
            colors = (
                np.asarray(colors)[:, :3].astype(np.uint8)
                if colors is not None and len(colors)
                else np.full((len(pts), 3), 180, np.uint8)
            )
            clouds.append((pts, colors))
        elif isinstance(geometry, trimesh.Trimesh):
            parts.append(_part_from_trimesh(geometry, np.asarray(transform)))
    if parts:
        return MeshScene(parts, up=up)
    if clouds:
        return PointCloudScene(
            np.concatenate([c[0] for c in clouds]), np.concatenate([c[1] for c in clouds]), radius=splat_radius, up=up
        )
    raise MapFormatError(f"the scene model {path.name} holds no triangles or points")
