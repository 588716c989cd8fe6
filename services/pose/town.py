"""A procedural 3D town for the demo map: textured ground and buildings, a street-level image
database rendered from it, and a geo-registration so poses convert to latitude/longitude.

Layout: a 3x3 grid of blocks (``block_size`` metres square) separated by streets
(``street_width``); the cameras drive along the four interior streets (the '#' between the
blocks), so every view has facades on both sides. Each block is lined with buildings of random
width, depth and height; every wall gets its own facade texture (wall colour and noise, floors
of windows, some lit, a ground floor of shop windows, doors and coloured signs), packed into
one atlas, so views are distinctive. The ground texture has asphalt, lane markings, crosswalks,
sidewalks and courtyards.

World frame: x east, y north, z up, metres, origin at the town centre (the centre of the
middle block). Everything is drawn with numpy and PIL from one seed: the same seed gives the
same bytes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from services.common.geometry import Camera, Pose
from services.common.georegistration import GeoRegistration
from services.pose.render import MeshPart, MeshScene

GROUND_TEXTURE_PX = 1024
ATLAS_WIDTH = 2048
FACADE_PX_PER_M = 8.0  # a 1.2 m window is ~10 px: enough for features at street-level distances
FLOOR_HEIGHT_M = 3.2
BUILDING_GAP_M = 0.12  # half the gap between neighbouring buildings


@dataclass
class Town:
    parts: list[MeshPart]
    """Ground (its own texture) and buildings (the facade atlas)."""
    streets: list[tuple[np.ndarray, np.ndarray]]
    """Centreline segments (start, end) of the streets the database cameras drive along."""
    geo: GeoRegistration
    seed: int
    building_count: int
    bounds: np.ndarray = field(default=None)

    def scene(self) -> MeshScene:
        return MeshScene(self.parts, up=(0.0, 0.0, 1.0))


def _hsv_to_rgb(h: float, s: float, v: float) -> tuple[int, int, int]:
    i = int(h * 6.0) % 6
    f = h * 6.0 - int(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    r, g, b = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    return int(r * 255), int(g * 255), int(b * 255)


def _noisy(rng: np.random.Generator, size: tuple[int, int], color, amplitude: float) -> Image.Image:
    """A flat colour with per-pixel noise (plaster, asphalt): texture for the features to hold on to."""
    base = np.asarray(color, dtype=np.float64)[None, None, :]
    noise = rng.normal(0.0, amplitude, (size[1], size[0], 1))
    return Image.fromarray(np.clip(base + noise, 0, 255).astype(np.uint8))


@dataclass(frozen=True)
class _Style:
    wall: tuple[int, int, int]
    window: tuple[int, int, int]
    frame: tuple[int, int, int]
    sign: tuple[int, int, int]
    bay_m: float
    window_w: float
    window_h: float


def _building_style(rng: np.random.Generator) -> _Style:
    hue = rng.uniform(0, 1)
    wall = _hsv_to_rgb(hue, rng.uniform(0.15, 0.6), rng.uniform(0.45, 0.9))
    window = _hsv_to_rgb(rng.uniform(0.5, 0.65), rng.uniform(0.2, 0.5), rng.uniform(0.15, 0.4))
    frame = _hsv_to_rgb(rng.uniform(0, 1), rng.uniform(0, 0.3), rng.uniform(0.7, 1.0))
    sign = _hsv_to_rgb(rng.uniform(0, 1), rng.uniform(0.6, 1.0), rng.uniform(0.6, 1.0))
    return _Style(wall, window, frame, sign, rng.uniform(2.6, 4.2), rng.uniform(0.9, 1.6), rng.uniform(1.2, 1.8))


def _facade(rng: np.random.Generator, style: _Style, width_m: float, height_m: float) -> Image.Image:
    ppm = FACADE_PX_PER_M
    w, h = max(8, round(width_m * ppm)), max(8, round(height_m * ppm))
    image = _noisy(rng, (w, h), style.wall, 6.0)
    draw = ImageDraw.Draw(image)
    bays = max(1, int(width_m // style.bay_m))
    bay_px = w / bays
    floors = max(1, int(height_m // FLOOR_HEIGHT_M))
    floor_px = h / floors
    # upper floors: a grid of windows, some lit, some with blinds
    for floor in range(1, floors):
        top = h - (floor + 1) * floor_px + 0.25 * floor_px
        for bay in range(bays):
            cx = (bay + 0.5) * bay_px
            half = 0.5 * style.window_w * ppm
            box = (cx - half, top, cx + half, top + style.window_h * ppm)
            draw.rectangle(box, fill=style.frame)
            lit = rng.uniform() < 0.2
            inner = tuple(np.clip(np.array(style.window) + (90 if lit else rng.integers(-20, 20)), 0, 255).tolist())
            draw.rectangle((box[0] + 1, box[1] + 1, box[2] - 1, box[3] - 1), fill=inner)
            if rng.uniform() < 0.3:  # blinds half down
                draw.rectangle((box[0] + 1, box[1] + 1, box[2] - 1, (box[1] + box[3]) / 2), fill=style.frame)
    # ground floor: shop windows and doors under a coloured sign band
    ground_top = h - floor_px
    draw.rectangle((0, ground_top, w, ground_top + 0.18 * floor_px), fill=style.sign)
    for bay in range(bays):
        left, right = bay * bay_px + 0.12 * bay_px, (bay + 1) * bay_px - 0.12 * bay_px
        if rng.uniform() < 0.35:  # a door
            mid = (left + right) / 2
            draw.rectangle((mid - 0.5 * ppm, ground_top + 0.3 * floor_px, mid + 0.5 * ppm, h), fill=style.frame)
            draw.rectangle(
                (mid - 0.4 * ppm, ground_top + 0.35 * floor_px, mid + 0.4 * ppm, h),
                fill=tuple(int(c * 0.5) for c in style.sign),
            )
        else:
            draw.rectangle((left, ground_top + 0.3 * floor_px, right, h - 0.1 * floor_px), fill=style.window)
    # a cornice line between floors
    for floor in range(1, floors):
        y = h - floor * floor_px
        draw.line((0, y, w, y), fill=tuple(int(c * 0.8) for c in style.wall), width=1)
    return image


def _ground_texture(
    rng: np.random.Generator, size_m: float, street_lines: Sequence[float], street_width: float
) -> Image.Image:
    px = GROUND_TEXTURE_PX
    scale = px / size_m
    image = _noisy(rng, (px, px), (96, 128, 72), 14.0)  # courtyards: grass
    draw = ImageDraw.Draw(image)
    half = size_m / 2

    def to_px(value: float) -> float:
        return (value + half) * scale

    sidewalk = 2.0
    for line in street_lines:  # sidewalks first, asphalt over them
        for a, b in ((to_px(line - street_width / 2 - sidewalk), to_px(line + street_width / 2 + sidewalk)),):
            draw.rectangle((a, 0, b, px), fill=(170, 165, 158))
            draw.rectangle((0, px - b, px, px - a), fill=(170, 165, 158))
    asphalt = np.asarray(_noisy(rng, (px, px), (62, 62, 66), 9.0))
    mask = Image.new("L", (px, px), 0)
    mask_draw = ImageDraw.Draw(mask)
    for line in street_lines:
        a, b = to_px(line - street_width / 2), to_px(line + street_width / 2)
        mask_draw.rectangle((a, 0, b, px), fill=255)
        mask_draw.rectangle((0, px - b, px, px - a), fill=255)
    image.paste(Image.fromarray(asphalt), (0, 0), mask)
    draw = ImageDraw.Draw(image)
    dash = 3.0 * scale
    for line in street_lines:
        c = to_px(line)
        for start in np.arange(0, px, 2 * dash):  # dashed centre lines, both directions
            draw.rectangle((c - 1, start, c + 1, start + dash), fill=(235, 235, 225))
            draw.rectangle((start, px - c - 1, start + dash, px - c + 1), fill=(235, 235, 225))
        for other in street_lines:  # crosswalk stripes at every intersection
            x, y = to_px(line), px - to_px(other)
            for k in range(-4, 5):
                offset = k * 1.1 * scale
                edge = street_width / 2 * scale
                draw.rectangle(
                    (x + offset - 0.3 * scale, y - edge - 2.5 * scale, x + offset + 0.3 * scale, y - edge),
                    fill=(225, 225, 220),
                )
                draw.rectangle(
                    (x + offset - 0.3 * scale, y + edge, x + offset + 0.3 * scale, y + edge + 2.5 * scale),
                    fill=(225, 225, 220),
                )
    return image


class _Atlas:
    """Shelf packing of facade images into one texture (rows left to right, then down)."""

    def __init__(self, width: int):
        self.width, self.images, self.x, self.y, self.row_height = width, [], 0, 0, 0

    def add(self, image: Image.Image) -> tuple[int, int, int, int]:
        w, h = image.size
        if self.x + w > self.width:
            self.x, self.y, self.row_height = 0, self.y + self.row_height + 1, 0
        box = (self.x, self.y, self.x + w, self.y + h)
        self.images.append((image, box))
        self.x += w + 1  # a pixel of gap keeps bilinear filtering from bleeding between walls
        self.row_height = max(self.row_height, h)
        return box

    def render(self) -> tuple[np.ndarray, int]:
        height = 1 << max(1, (self.y + self.row_height - 1).bit_length())  # power of two for mipmaps
        sheet = Image.new("RGB", (self.width, height), (128, 128, 128))
        for image, box in self.images:
            sheet.paste(image, box[:2])
        return np.asarray(sheet), height


def generate_town(
    seed: int = 0,
    block_size: float = 30.0,
    street_width: float = 12.0,
    geo: GeoRegistration = GeoRegistration(45.0628, 7.6624, 240.0),
) -> Town:
    """Build the town mesh in memory (deterministic in ``seed``). The default geo-registration
    puts it in Turin."""
    rng = np.random.default_rng(seed)
    pitch = block_size + street_width
    street_lines = [-pitch / 2, pitch / 2]  # the two interior streets each way: '#'
    size_m = 3 * pitch
    atlas = _Atlas(ATLAS_WIDTH)
    walls: list[tuple[np.ndarray, tuple[int, int, int, int]]] = []  # (4 corners, atlas box)
    roofs: list[tuple[np.ndarray, tuple[int, int, int]]] = []
    building_count = 0
    for bx in (-1, 0, 1):
        for by in (-1, 0, 1):
            x0, y0 = bx * pitch - block_size / 2, by * pitch - block_size / 2
            for side in range(4):  # buildings along each side of the block, facing the street
                position = 0.0
                while position < block_size - 4.0:
                    width = min(rng.uniform(7.0, 14.0), block_size - position)
                    depth = rng.uniform(7.0, 11.0)
                    height = float(rng.choice([2, 3, 4, 5, 6])) * FLOOR_HEIGHT_M + rng.uniform(0.3, 1.2)
                    # neighbours never share a wall plane (coplanar walls z-fight): a gap between
                    # them and a setback from the street that differs from the gap
                    setback = float(rng.choice([0.0, 0.25, 0.5]))
                    footprint = _footprint(
                        side, position + BUILDING_GAP_M, width - 2 * BUILDING_GAP_M, depth, setback, x0, y0, block_size
                    )
                    style = _building_style(rng)
                    for k in range(4):
                        a, b = footprint[k], footprint[(k + 1) % 4]
                        length = float(np.linalg.norm(b - a))
                        box = atlas.add(_facade(rng, style, length, height))
                        walls.append((np.array([[*a, 0.0], [*b, 0.0], [*b, height], [*a, height]]), box))
                    roofs.append(
                        (
                            np.array([[*p, height] for p in footprint]),
                            _hsv_to_rgb(rng.uniform(0, 0.1), rng.uniform(0.1, 0.4), rng.uniform(0.3, 0.5)),
                        )
                    )
                    building_count += 1
                    position += width
    roof_boxes = [atlas.add(Image.new("RGB", (4, 4), color)) for _, color in roofs]
    atlas_image, atlas_height = atlas.render()

    vertices, uvs, faces = [], [], []
    for corners, box in list(walls) + [(r[0], b) for r, b in zip(roofs, roof_boxes)]:
        u0, u1 = (box[0] + 0.5) / ATLAS_WIDTH, (box[2] - 0.5) / ATLAS_WIDTH
        v_top, v_bottom = 1.0 - (box[1] + 0.5) / atlas_height, 1.0 - (box[3] - 0.5) / atlas_height
        base = len(vertices)
        vertices.extend(corners)
        uvs.extend([(u0, v_bottom), (u1, v_bottom), (u1, v_top), (u0, v_top)])
        faces.extend([(base, base + 1, base + 2), (base, base + 2, base + 3)])
    buildings = MeshPart(np.array(vertices), np.array(faces), uv=np.array(uvs), texture=atlas_image)

    half = size_m / 2
    ground = MeshPart(
        np.array([[-half, -half, 0.0], [half, -half, 0.0], [half, half, 0.0], [-half, half, 0.0]]),
        np.array([[0, 1, 2], [0, 2, 3]]),
        uv=np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]),
        texture=np.asarray(_ground_texture(rng, size_m, street_lines, street_width)),
    )
    margin = street_width  # cameras stop before the town's edge
    streets = []
    for line in street_lines:
        streets.append((np.array([line, -half + margin]), np.array([line, half - margin])))  # north-south
        streets.append((np.array([-half + margin, line]), np.array([half - margin, line])))  # east-west
    town = Town([ground, buildings], streets, geo, seed, building_count)
    town.bounds = np.array([[-half, -half, 0.0], [half, half, float(np.max(np.array(vertices)[:, 2]))]])
    return town


def _footprint(
    side: int, position: float, width: float, depth: float, setback: float, x0: float, y0: float, block_size: float
) -> np.ndarray:
    """Counter-clockwise footprint corners of a building on ``side`` (0 south, 1 east, 2 north,
    3 west) of the block with south-west corner (x0, y0), ``position`` metres along the side,
    its front ``setback`` metres behind the block edge."""
    s, f, b = block_size, setback, setback + depth
    if side == 0:
        corners = [(position, f), (position + width, f), (position + width, b), (position, b)]
    elif side == 1:
        corners = [(s - f, position), (s - f, position + width), (s - b, position + width), (s - b, position)]
    elif side == 2:
        corners = [
            (s - position, s - f),
            (s - position - width, s - f),
            (s - position - width, s - b),
            (s - position, s - b),
        ]
    else:
        corners = [(f, s - position), (f, s - position - width), (b, s - position - width), (b, s - position)]
    return np.array(corners, dtype=np.float64) + [x0, y0]


def write_town(town: Town, folder: str | Path) -> Path:
    """Write ``town.obj`` + ``town.mtl`` + ``ground.png`` + ``facades.png`` into ``folder``;
    returns the OBJ path (loadable with :func:`services.pose.render.load_scene`)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names = ["ground", "facades"]
    for part, name in zip(town.parts, names):
        Image.fromarray(part.texture).save(folder / f"{name}.png", optimize=False)
    (folder / "town.mtl").write_text(
        "".join(f"newmtl {n}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd {n}.png\n\n" for n in names), encoding="utf-8"
    )
    lines = [f"# vloc procedural town, seed {town.seed}; x east, y north, z up (metres)", "mtllib town.mtl"]
    offset = 0
    for part, name in zip(town.parts, names):
        lines.append(f"o {name}")
        lines += [f"v {x:.4f} {y:.4f} {z:.4f}" for x, y, z in part.vertices]
        lines += [f"vt {u:.6f} {v:.6f}" for u, v in part.uv]
        lines.append(f"usemtl {name}")
        lines += [
            f"f {a + offset + 1}/{a + offset + 1} {b + offset + 1}/{b + offset + 1} {c + offset + 1}/{c + offset + 1}"
            for a, b, c in part.faces
        ]
        offset += len(part.vertices)
    path = folder / "town.obj"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def street_pose(x: float, y: float, heading_deg: float, height: float = 1.6, pitch_deg: float = 0.0) -> Pose:
    """A camera at (x, y, height) looking towards compass ``heading_deg`` (0 north, 90 east),
    tilted up by ``pitch_deg``."""
    heading, pitch = math.radians(heading_deg), math.radians(pitch_deg)
    forward = np.array([math.sin(heading) * math.cos(pitch), math.cos(heading) * math.cos(pitch), math.sin(pitch)])
    right = np.array([math.cos(heading), -math.sin(heading), 0.0])
    down = np.cross(forward, right)
    return Pose.from_center(np.stack([right, down, forward]), [x, y, height])


STREET_CAMERA = Camera.pinhole(320, 240, 240.0)  # ~67 degrees horizontal field of view


@dataclass
class StreetDatabase:
    images: np.ndarray  # (N, H, W, 3) uint8
    poses: list[Pose]  # COLMAP world-to-camera
    camera: Camera
    names: list[str]
    headings: np.ndarray  # compass degrees
    geo: GeoRegistration

    def geo_records(self) -> list[dict]:
        """One dict per image: name, lat, lon, height, heading, qvec, tvec (for a map's image table)."""
        out = []
        for name, pose in zip(self.names, self.poses):
            record = {"name": name, **self.geo.pose_to_geo(pose)}
            record.update(qvec=list(pose.qvec), tvec=list(pose.tvec))
            out.append(record)
        return out


def render_street_database(
    town: Town,
    scene: MeshScene | None = None,
    spacing: float = 4.0,
    headings: Sequence[float] = (0.0, 60.0, 120.0, 180.0, 240.0, 300.0),
    camera: Camera = STREET_CAMERA,
    height: float = 1.6,
) -> StreetDatabase:
    """Street-level views every ``spacing`` metres along the town's streets, at each heading."""
    scene = scene or town.scene()
    poses, names, heading_list = [], [], []
    for index, (start, end) in enumerate(town.streets):
        length = float(np.linalg.norm(end - start))
        for step in range(int(length // spacing) + 1):
            x, y = start + (end - start) * (step * spacing / length)
            for heading in headings:
                poses.append(street_pose(float(x), float(y), heading, height))
                names.append(f"street{index}_{step:03d}_h{int(heading):03d}.png")
                heading_list.append(heading)
    images = scene.render(camera, poses).color
    return StreetDatabase(images, poses, camera, names, np.array(heading_list), town.geo)
