"""Every model the scene loads, written by code: no binary asset is shipped.

* the UR5 arm with a suction tip, built from :data:`labkit.kinematics.UR5_DH`;
* the five object shapes and five container shapes of Table 1, as compounds of
  boxes, cylinders and convex prisms (concave shapes are unions of convex
  pieces, because a physics engine collides convex shapes only);
* the table.

Files go to a cache folder (``$LABKIT_CACHE`` or ``~/.cache/labkit``) keyed by a
hash of their text, never to the source tree, so an edit here can never load a
stale file.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labkit import geometry
from labkit.atomic import write_text
from labkit.catalog import CONTAINER_SHAPES, OBJECT_SHAPES, RGBA
from labkit.kinematics import SUCTION_TOOL_LENGTH_M, UR5_DH

#: Top surface of the table is z = 0; the table is a real slab below it.
TABLE_THICKNESS_M = 0.05
#: The table's extent in x and y (the robot stands just off its near edge).
TABLE_X_RANGE_M = (0.1, 0.95)
TABLE_Y_RANGE_M = (-0.6, 0.6)

OBJECT_MASS_KG = 0.05
CONTAINER_MASS_KG = 0.8
FRICTION = 0.8


@dataclass(frozen=True)
class ShapeInfo:
    """What the simulator and the oracle need to know about a shape.

    ``radius_m`` bounds the footprint (used to place items without overlap);
    ``height_m`` is the top above the base; ``grasp_offset_m`` is a point on
    the top face (in the item's frame) where suction finds material;
    ``inner_half_extent_m`` is the half-size of the region that counts as
    inside a container, and ``floor_m`` the height an object rests on there.
    """

    shape: str
    radius_m: float
    height_m: float
    grasp_offset_m: tuple[float, float] = (0.0, 0.0)
    inner_half_extent_m: tuple[float, float] = (0.0, 0.0)
    floor_m: float = 0.0


# --------------------------------------------------------------------------- URDF text


def _origin(xyz=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0)) -> str:
    fmt = lambda v: " ".join(f"{x:.6g}" for x in v)  # noqa: E731
    return f'<origin xyz="{fmt(xyz)}" rpy="{fmt(rpy)}"/>'


def _box(size, xyz=(0, 0, 0), rpy=(0, 0, 0)) -> str:
    return f'{_origin(xyz, rpy)}<geometry><box size="{size[0]:.6g} {size[1]:.6g} {size[2]:.6g}"/></geometry>'


def _cylinder(radius, length, xyz=(0, 0, 0), rpy=(0, 0, 0)) -> str:
    return f'{_origin(xyz, rpy)}<geometry><cylinder radius="{radius:.6g}" length="{length:.6g}"/></geometry>'


def _mesh(filename: str, xyz=(0, 0, 0)) -> str:
    return f'{_origin(xyz)}<geometry><mesh filename="{filename}" scale="1 1 1"/></geometry>'


def _inertial(mass: float, half_extent: float) -> str:
    inertia = mass * (2 * half_extent) ** 2 / 6.0  # a solid cube of that size
    return (
        f'<inertial>{_origin()}<mass value="{mass:.6g}"/>'
        f'<inertia ixx="{inertia:.6g}" ixy="0" ixz="0" iyy="{inertia:.6g}" iyz="0" izz="{inertia:.6g}"/></inertial>'
    )


def _link(name: str, pieces: list[str], rgba, mass: float, half_extent: float, visual_pieces=None) -> str:
    """A link whose collision is the union of ``pieces`` (visual: the same, unless given)."""
    color = f'<material name="{name}_c"><color rgba="{" ".join(f"{c:.3g}" for c in rgba)}"/></material>'
    visuals = "".join(f"<visual>{g}{color}</visual>" for g in (visual_pieces or pieces))
    collisions = "".join(f"<collision>{g}</collision>" for g in pieces)
    return f'<link name="{name}">{_inertial(mass, half_extent)}{visuals}{collisions}</link>'


def _contact(friction: float = FRICTION) -> str:
    return f'<contact><lateral_friction value="{friction}"/><rolling_friction value="0.0001"/></contact>'


# --------------------------------------------------------------------------- meshes


def _prism_obj(polygon: np.ndarray, height: float) -> str:
    """Wavefront OBJ text of a polygon (star-shaped about its centroid) extruded up ``height``."""
    centre = polygon.mean(axis=0)
    n = len(polygon)
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for z in (0.0, height) for x, y in polygon]
    lines += [f"v {centre[0]:.6f} {centre[1]:.6f} 0", f"v {centre[0]:.6f} {centre[1]:.6f} {height:.6f}"]
    bottom_c, top_c = 2 * n + 1, 2 * n + 2
    for i in range(n):
        j = (i + 1) % n
        b0, b1, t0, t1 = i + 1, j + 1, n + i + 1, n + j + 1
        lines += [f"f {b0} {t1} {t0}", f"f {b0} {b1} {t1}", f"f {t0} {t1} {top_c}", f"f {b1} {b0} {bottom_c}"]
    return "\n".join(lines) + "\n"


def _star_polygon(outer_m: float, inner_m: float, points: int = 5) -> np.ndarray:
    angles = np.arange(2 * points) * np.pi / points + np.pi / 2
    radii = np.where(np.arange(2 * points) % 2 == 0, outer_m, inner_m)
    cos, sin = geometry.cos_sin(angles)
    return np.stack([radii * cos, radii * sin], axis=1)


# --------------------------------------------------------------------------- shapes


class _Writer:
    """Collects files for one cache folder and writes each atomically."""

    def __init__(self) -> None:
        self.files: dict[str, str] = {}

    def add(self, name: str, text: str) -> str:
        self.files[name] = text
        return name

    def write(self, folder: Path) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        for name, text in self.files.items():
            target = folder / name
            if target.exists() and target.read_bytes() == text.encode("utf-8"):  # byte for byte: \r\n differs
                continue
            write_text(target, text)


def _object_shape(shape: str, w: _Writer) -> tuple[ShapeInfo, list[str], list[str] | None]:
    """Collision pieces (and visual pieces where they differ) of a movable object."""
    if shape == "block":
        s = 0.04
        return ShapeInfo(shape, radius_m=s * 0.72, height_m=s), [_box((s, s, s), (0, 0, s / 2))], None
    if shape == "L-shaped block":
        h, long_m, arm = 0.03, 0.05, 0.02
        bar = _box((long_m, arm, h), (0, -(long_m - arm) / 2, h / 2))
        leg = _box((arm, long_m - arm, h), (-(long_m - arm) / 2, arm / 2, h / 2))
        info = ShapeInfo(shape, radius_m=0.037, height_m=h, grasp_offset_m=(0.0, -(long_m - arm) / 2))
        return info, [bar, leg], None
    if shape == "round":
        r, h = 0.022, 0.03
        return ShapeInfo(shape, radius_m=r, height_m=h), [_cylinder(r, h, (0, 0, h / 2))], None
    if shape == "star":
        outer, inner, h = 0.03, 0.013, 0.025
        poly = _star_polygon(outer, inner)
        visual = [_mesh(w.add("star_visual.obj", _prism_obj(poly, h)))]
        centre = poly[1::2]  # the inner vertices form the convex pentagon at the centre
        pieces = [_mesh(w.add("star_centre.obj", _prism_obj(centre, h)))]
        for k in range(5):
            tri = np.array([poly[2 * k - 1], poly[2 * k], poly[(2 * k + 1) % 10]])
            pieces.append(_mesh(w.add(f"star_point{k}.obj", _prism_obj(tri, h))))
        return ShapeInfo(shape, radius_m=outer, height_m=h), pieces, visual
    if shape == "flower":
        h, centre_r, petal_r, ring = 0.025, 0.012, 0.011, 0.017
        pieces = [_cylinder(centre_r, h, (0, 0, h / 2))]
        for k in range(5):
            a = 2 * math.pi * k / 5 + math.pi / 2
            pieces.append(_cylinder(petal_r, h, (ring * math.cos(a), ring * math.sin(a), h / 2)))
        return ShapeInfo(shape, radius_m=ring + petal_r, height_m=h), pieces, None
    raise ValueError(f"unknown object shape {shape!r}; valid: {', '.join(OBJECT_SHAPES)}")


def _ring_walls(radius: float, height: float, thickness: float, z0: float, segments: int = 16) -> list[str]:
    """A round wall as ``segments`` boxes (a polygonal ring)."""
    length = 2 * radius * math.tan(math.pi / segments) + thickness
    walls = []
    for k in range(segments):
        a = 2 * math.pi * k / segments
        xyz = ((radius + thickness / 2) * math.cos(a), (radius + thickness / 2) * math.sin(a), z0 + height / 2)
        walls.append(_box((thickness, length, height), xyz, (0, 0, a)))
    return walls


def _square_walls(inner_half: float, height: float, thickness: float, z0: float) -> list[str]:
    """Four walls around a square opening of half-size ``inner_half``."""
    offset, length = inner_half + thickness / 2, 2 * (inner_half + thickness)
    return [
        _box((length, thickness, height), (0, offset, z0 + height / 2)),
        _box((length, thickness, height), (0, -offset, z0 + height / 2)),
        _box((thickness, length, height), (offset, 0, z0 + height / 2)),
        _box((thickness, length, height), (-offset, 0, z0 + height / 2)),
    ]


def _container_shape(shape: str) -> tuple[ShapeInfo, list[str]]:
    """Collision pieces of a container; its frame sits at the centre of its base."""
    wall = 0.008
    if shape == "bowl":
        inner, floor, height = 0.065, 0.01, 0.045
        pieces = [_cylinder(inner + wall, floor, (0, 0, floor / 2))] + _ring_walls(inner, height - floor, wall, floor)
        half = inner / math.sqrt(2)
        return ShapeInfo(shape, inner + wall, height, (inner + wall / 2, 0), (half, half), floor), pieces
    if shape == "box":
        inner, floor, height = 0.06, 0.01, 0.055
        pieces = [_box((2 * (inner + wall),) * 2 + (floor,), (0, 0, floor / 2))]
        pieces += _square_walls(inner, height - floor, wall, floor)
        radius = (inner + wall) * math.sqrt(2)
        return ShapeInfo(shape, radius, height, (inner + wall / 2, 0), (inner, inner), floor), pieces
    if shape == "pan":
        inner, floor, height, handle = 0.065, 0.008, 0.028, 0.07
        pieces = [_cylinder(inner + wall, floor, (0, 0, floor / 2))] + _ring_walls(inner, height - floor, wall, floor)
        pieces.append(_box((handle, 0.022, 0.012), (-(inner + wall + handle / 2), 0, 0.006)))
        half = inner / math.sqrt(2)
        return ShapeInfo(shape, inner + wall + handle, height, (inner + wall / 2, 0), (half, half), floor), pieces
    if shape == "frame":
        inner, bar, height = 0.06, 0.016, 0.012
        pieces = _square_walls(inner, height, bar, 0.0)
        radius = (inner + bar) * math.sqrt(2)
        return ShapeInfo(shape, radius, height, (inner + bar / 2, 0), (inner, inner), 0.0), pieces
    if shape == "pallet":
        half, deck, runner = 0.075, 0.012, 0.014
        pieces = [_box((2 * half, 2 * half, deck), (0, 0, runner + deck / 2))]
        pieces += [_box((2 * half, 0.025, runner), (0, y, runner / 2)) for y in (-half + 0.0125, 0.0, half - 0.0125)]
        top = runner + deck
        return ShapeInfo(shape, half * math.sqrt(2), top, (0.0, 0.0), (half, half), top), pieces
    raise ValueError(f"unknown container {shape!r}; valid: {', '.join(CONTAINER_SHAPES)}")


def _item_urdf(name: str, pieces: list[str], visual: list[str] | None, rgba, mass: float, radius: float) -> str:
    link = _link("base", pieces, rgba, mass, radius / 2, visual)
    return f'<?xml version="1.0"?><robot name="{name}">{link.replace("</link>", _contact() + "</link>")}</robot>\n'


# --------------------------------------------------------------------------- robot and table


def _rpy_aligning_z(v: np.ndarray) -> tuple[float, float, float]:
    """Roll-pitch-yaw that turns the z axis onto direction ``v`` (for cylinders)."""
    v = v / geometry.norm(v)
    pitch = math.atan2(math.hypot(v[0], v[1]), v[2])
    yaw = math.atan2(v[1], v[0])
    return (0.0, pitch, yaw)


def _ur5_urdf() -> str:
    """The UR5 as a chain of cylinders placed by its DH table, ending in a suction tip."""
    grey, dark = (0.62, 0.64, 0.68, 1.0), (0.2, 0.2, 0.22, 1.0)
    housing_r = (0.06, 0.054, 0.045, 0.04, 0.04, 0.04)
    parts = [_link("base_link", [_cylinder(0.075, 0.06, (0, 0, 0.03))], dark, 4.0, 0.05)]
    for i, (d, a, _alpha) in enumerate(UR5_DH):
        bone = np.array([a, 0.0, d])
        pieces = [_cylinder(housing_r[i], 0.11, (0, 0, 0))]
        if geometry.norm(bone) > 1e-9:
            pieces.append(_cylinder(housing_r[i] * 0.7, geometry.norm(bone), bone / 2, _rpy_aligning_z(bone)))
        parts.append(_link(f"link{i + 1}", pieces, grey, 2.0 if i < 3 else 1.0, 0.05))
    # joint i+1 sits where DH frame i ends: translate (a_i, 0, d_i), then roll alpha_i
    origins = [((0, 0, 0), (0, 0, 0))] + [((a, 0, d), (alpha, 0, 0)) for d, a, alpha in UR5_DH[:-1]]
    parents = ["base_link"] + [f"link{i}" for i in range(1, 6)]
    limits = ('<limit lower="-6.2832" upper="6.2832" effort="{e}" velocity="3.15"/>')
    for i, ((xyz, rpy), parent) in enumerate(zip(origins, parents)):
        effort = 150 if i < 3 else 28
        parts.append(
            f'<joint name="joint{i + 1}" type="revolute"><parent link="{parent}"/><child link="link{i + 1}"/>'
            f'{_origin(xyz, rpy)}<axis xyz="0 0 1"/>{limits.format(e=effort)}<dynamics damping="0.5"/></joint>'
        )
    d6, a6, alpha6 = UR5_DH[-1]
    tool_body = SUCTION_TOOL_LENGTH_M - 0.015
    parts.append(_link("suction_body", [_cylinder(0.018, tool_body, (0, 0, tool_body / 2))], dark, 0.2, 0.02))
    parts.append(_link("suction_tip", [_cylinder(0.012, 0.015, (0, 0, -0.0075))], dark, 0.05, 0.01))
    parts.append(
        f'<joint name="flange" type="fixed"><parent link="link6"/><child link="suction_body"/>'
        f'{_origin((a6, 0, d6), (alpha6, 0, 0))}</joint>'
        f'<joint name="tip" type="fixed"><parent link="suction_body"/><child link="suction_tip"/>'
        f'{_origin((0, 0, SUCTION_TOOL_LENGTH_M))}</joint>'
    )
    return f'<?xml version="1.0"?><robot name="ur5_suction">{"".join(parts)}</robot>\n'


def _table_urdf() -> str:
    (x0, x1), (y0, y1) = TABLE_X_RANGE_M, TABLE_Y_RANGE_M
    size = (x1 - x0, y1 - y0, TABLE_THICKNESS_M)
    centre = ((x0 + x1) / 2, (y0 + y1) / 2, -TABLE_THICKNESS_M / 2)
    link = _link("base", [_box(size, centre)], (0.78, 0.74, 0.68, 1.0), 0.0, 0.5)
    return f'<?xml version="1.0"?><robot name="table">{link.replace("</link>", _contact() + "</link>")}</robot>\n'


# --------------------------------------------------------------------------- public


@dataclass(frozen=True)
class AssetLibrary:
    """Paths of every URDF and the geometry facts of every shape."""

    folder: Path
    robot_urdf: Path
    table_urdf: Path
    shapes: dict[str, ShapeInfo]

    def item_urdf(self, color: str, shape: str) -> Path:
        """The URDF of one catalog item (a shape in a color)."""
        return self.folder / f"{_slug(shape)}_{color}.urdf"


def _slug(shape: str) -> str:
    return shape.lower().replace(" ", "_").replace("-", "_")


def _build() -> tuple[_Writer, dict[str, ShapeInfo]]:
    w, shapes = _Writer(), {}
    w.add("ur5_suction.urdf", _ur5_urdf())
    w.add("table.urdf", _table_urdf())
    for shape in OBJECT_SHAPES + CONTAINER_SHAPES:
        if shape in OBJECT_SHAPES:
            info, pieces, visual = _object_shape(shape, w)
            mass = OBJECT_MASS_KG
        else:
            (info, pieces), visual, mass = _container_shape(shape), None, CONTAINER_MASS_KG
        shapes[shape] = info
        for color, rgba in RGBA.items():
            w.add(f"{_slug(shape)}_{color}.urdf", _item_urdf(f"{color}_{_slug(shape)}", pieces, visual, rgba, mass, info.radius_m))
    return w, shapes


def cache_dir() -> Path:
    """Where generated assets live: ``$LABKIT_CACHE/assets`` or ``~/.cache/labkit/assets``."""
    root = os.environ.get("LABKIT_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "labkit") / "assets"


_LIBRARY: AssetLibrary | None = None


def asset_library() -> AssetLibrary:
    """Write (once per process) and return every asset the scene needs."""
    global _LIBRARY
    if _LIBRARY is None:
        writer, shapes = _build()
        digest = hashlib.sha256("".join(k + v for k, v in sorted(writer.files.items())).encode()).hexdigest()[:12]
        folder = cache_dir() / digest
        writer.write(folder)
        _LIBRARY = AssetLibrary(folder, folder / "ur5_suction.urdf", folder / "table.urdf", shapes)
    return _LIBRARY
