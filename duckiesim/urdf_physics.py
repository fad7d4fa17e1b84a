"""A URDF as MuJoCo takes it: what Gazebo accepts and MuJoCo's compiler refuses, fixed and said.

Gazebo loads descriptions that MuJoCo rejects or simulates differently. Each fix here is reported
as a one-line notice naming the link and what changed:
- inertias whose principal moments break the triangle inequality (A + B >= C): Gazebo's ODE
  integrates them, MuJoCo refuses them. The smaller moments are raised just enough;
- links that move (wheels) with no or zero inertia: given that of their collision geometry;
- collision meshes MuJoCo cannot read (it reads STL, OBJ and MSH): their bounding box instead;
- duplicate ``<collision name>`` / ``<visual name>`` (MuJoCo names geoms from them and warns):
  the names are dropped, nothing refers to them;
- visuals are dropped (duckiesim never renders the robot, and a ``.dae`` visual would need a
  mesh reader MuJoCo does not have);
- casters: links other than the drive wheels whose collision reaches the floor. A fixed caster
  (a box, a sphere on a fixed joint) drags in a physics engine where the real one swivels and
  rolls; they are made frictionless (world.py).
"""

from __future__ import annotations

import copy
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from duckiesim.errors import RobotDescriptionError

MUJOCO_MESH_SUFFIXES = (".stl", ".obj", ".msh")
FLOOR_CONTACT_M = 0.005  # a collision this close above the wheels' contact plane touches the floor
MIN_MOMENT = 1e-9  # kg m^2: below this MuJoCo takes a moving body as massless
DEFAULT_DENSITY = 1000.0  # kg/m^3 for a moving link with no inertia (what MuJoCo assumes for geoms)


@dataclass(frozen=True)
class PreparedUrdf:
    urdf: str
    notices: tuple[str, ...]
    caster_links: tuple[str, ...]
    outline_xy: np.ndarray  # (K, 2) points of the collision geometry's outline in the root frame's plane


def prepare(root: ET.Element, urdf_model, wheel_links: tuple[str, str], wheel_bottom_z: float,
            frictionless: tuple[str, ...], source: str) -> PreparedUrdf:
    """The MuJoCo-ready URDF text of ``root`` (left untouched), with notices of what changed;
    ``frictionless``: the links the description itself makes so (mu1 = mu2 = 0)."""
    root = copy.deepcopy(root)
    notices: list[str] = []
    base = urdf_model.base_link
    moving = set(wheel_links) | {joint.child for joint in urdf_model.joint_map.values() if joint.type != "fixed"}
    casters, outline = [], [np.zeros((0, 2))]
    for link in root.findall("link"):
        name = link.get("name", "")
        for visual in link.findall("visual"):
            link.remove(visual)
        for collision in link.findall("collision"):
            collision.attrib.pop("name", None)
            if not _readable_mesh(link, collision, name, source, notices):
                link.remove(collision)
        base_T_link = urdf_model.get_transform(name, base) if name in urdf_model.link_map else np.eye(4)
        lowest = math.inf
        for collision in link.findall("collision"):
            shape = _collision_shape(collision, base_T_link)
            if shape is None:
                continue
            low_z, points_xy = shape
            lowest = min(lowest, low_z)
            outline.append(points_xy)
        if name not in wheel_links and lowest <= wheel_bottom_z + FLOOR_CONTACT_M:
            casters.append(name)
        if name in casters and name not in frictionless:
            notices.append(f"link '{name}' touches the floor ({(lowest - wheel_bottom_z) * 1000:+.1f} mm from the "
                           f"wheels' contact): a caster, made frictionless (a fixed caster drags where a real one rolls)")
        _fix_inertia(link, name, name in moving, source, notices)
    outline = np.vstack(outline)
    reach = float(np.hypot(*outline.T).max()) if len(outline) else 0.0
    masses = {link.get("name"): _mass(link) for link in root.findall("link")}
    total = sum(masses.values())
    for link in root.findall("link"):  # after the fixes: what the physics will integrate
        gyration = _gyration_radius(link)
        heavy = masses[link.get("name")] >= 0.2 * total  # a hubcap's placeholder inertia moves nothing
        if reach > 0 and heavy and gyration > GYRATION_PLAUSIBLE * reach:
            notices.append(f"link '{link.get('name')}': its inertia is that of a body {gyration:.2f} m in radius of "
                           f"gyration, the robot reaches {reach:.2f} m: a placeholder? (it turns sluggishly, and "
                           f"its wheels slip)")
    return PreparedUrdf(ET.tostring(root, encoding="unicode"), tuple(notices), tuple(casters), outline)


GYRATION_PLAUSIBLE = 1.5  # a link's radius of gyration at most this many times the robot's reach


def _mass(link: ET.Element) -> float:
    mass = link.find("inertial/mass")
    try:
        return max(float(mass.get("value", "0")), 0.0) if mass is not None else 0.0
    except ValueError:
        return 0.0


def _gyration_radius(link: ET.Element) -> float:
    inertial = link.find("inertial")
    mass = inertial.find("mass") if inertial is not None else None
    inertia = inertial.find("inertia") if inertial is not None else None
    try:
        value = float(mass.get("value", "0")) if mass is not None else 0.0
        largest = max(float(inertia.get(key, "0")) for key in ("ixx", "iyy", "izz")) if inertia is not None else 0.0
    except ValueError:
        return 0.0
    return math.sqrt(largest / value) if value > 0 and largest > 0 else 0.0


def _mesh_path(mesh: ET.Element) -> Path:
    filename = (mesh.get("filename") or "").strip()
    return Path(filename[len("file://"):] if filename.startswith("file://") else filename)


def _readable_mesh(link: ET.Element, collision: ET.Element, name: str, source: str, notices: list[str]) -> bool:
    """False if the collision is a mesh nothing can read (it is dropped); a mesh MuJoCo cannot
    read but can be measured becomes its bounding box. The file name is made absolute (a
    relative one is the description's folder's, a ``file://`` URI its path)."""
    geometry = collision.find("geometry")
    mesh = geometry.find("mesh") if geometry is not None else None
    if mesh is None:
        return True
    filename = (mesh.get("filename") or "").strip()
    if filename.startswith("package://"):
        package = filename[len("package://"):].split("/", 1)[0]
        raise RobotDescriptionError(f"{source}: link '{name}': collision mesh {filename}: unknown package "
                                    f"'{package}' (pass --package {package}=DIR)")
    path = _mesh_path(mesh)
    if not path.is_absolute() and str(path) and Path(source).parent.joinpath(path).is_file():
        path = Path(source).parent.joinpath(path)
    if not path.is_file():
        raise RobotDescriptionError(f"{source}: link '{name}': collision mesh {str(path) or '(no filename)'} not found")
    mesh.set("filename", str(path.resolve()))
    if path.suffix.lower() in MUJOCO_MESH_SUFFIXES:
        return True
    low_high = _mesh_bounds(path)
    if low_high is None:
        notices.append(f"link '{name}': collision mesh {path.name} is in a format MuJoCo cannot read "
                       f"(it reads {', '.join(MUJOCO_MESH_SUFFIXES)}) nor trimesh: the collision is left out")
        return False
    scale = np.array([float(v) for v in (mesh.get("scale") or "1 1 1").split()])
    low, high = low_high[0] * scale, low_high[1] * scale
    low, high = np.minimum(low, high), np.maximum(low, high)
    origin = collision.find("origin")
    if origin is None:
        origin = ET.SubElement(collision, "origin", xyz="0 0 0", rpy="0 0 0")
    xyz = np.array([float(v) for v in (origin.get("xyz") or "0 0 0").split()])
    rpy = [float(v) for v in (origin.get("rpy") or "0 0 0").split()]
    from scipy.spatial.transform import Rotation

    centre = xyz + Rotation.from_euler("xyz", rpy).as_matrix() @ ((low + high) / 2)
    origin.set("xyz", " ".join(f"{v:.9g}" for v in centre))
    geometry.remove(mesh)
    ET.SubElement(geometry, "box", size=" ".join(f"{max(v, 1e-4):.9g}" for v in high - low))
    notices.append(f"link '{name}': collision mesh {path.name} is in a format MuJoCo cannot read (it reads "
                   f"{', '.join(MUJOCO_MESH_SUFFIXES)}): its bounding box "
                   f"({' x '.join(f'{v:.3g}' for v in high - low)} m) instead")
    return True


def _mesh_bounds(path: Path):
    """(low, high) corners of a mesh file's vertices, or None if it cannot be read."""
    if path.suffix.lower() == ".dae":
        return _collada_bounds(path)
    try:
        import trimesh

        mesh = trimesh.load(str(path), force="mesh")
        bounds = np.asarray(mesh.bounds, dtype=float)
    except Exception:  # trimesh raises many kinds for formats it lacks a reader for
        return None
    return (bounds[0], bounds[1]) if bounds.shape == (2, 3) and np.isfinite(bounds).all() else None


def _collada_bounds(path: Path):
    """COLLADA without a COLLADA reader: the vertex positions' float arrays (node transforms are
    not applied: a bounding box of the parts as modelled), in the file's unit."""
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError):
        return None
    namespace = root.tag[:root.tag.index("}") + 1] if root.tag.startswith("{") else ""
    unit = root.find(f"{namespace}asset/{namespace}unit")
    try:
        scale = float(unit.get("meter", "1")) if unit is not None else 1.0
        arrays = [np.array(element.text.split(), dtype=float) for element in root.iter(f"{namespace}float_array")
                  if "position" in (element.get("id") or "").lower() and element.text]
    except ValueError:
        return None
    points = np.concatenate([a[: len(a) // 3 * 3].reshape(-1, 3) for a in arrays]) * scale if arrays else np.zeros((0, 3))
    if not len(points) or not np.isfinite(points).all():
        return None
    return points.min(axis=0), points.max(axis=0)


def _origin_matrix(element: ET.Element) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    origin = element.find("origin")
    matrix = np.eye(4)
    if origin is not None:
        matrix[:3, 3] = [float(v) for v in (origin.get("xyz") or "0 0 0").split()]
        matrix[:3, :3] = Rotation.from_euler("xyz", [float(v) for v in (origin.get("rpy") or "0 0 0").split()]).as_matrix()
    return matrix


def _collision_shape(collision: ET.Element, base_T_link: np.ndarray):
    """(lowest z, (K, 2) outline points in the plane) of a collision in the root frame, or None."""
    geometry = collision.find("geometry")
    if geometry is None:
        return None
    base_T_geom = base_T_link @ _origin_matrix(collision)
    rotation, centre = base_T_geom[:3, :3], base_T_geom[:3, 3]
    shape = next(iter(geometry), None)
    if shape is None:
        return None
    if shape.tag == "box":
        half = np.array([float(v) for v in shape.get("size", "0 0 0").split()]) / 2
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    elif shape.tag == "sphere":
        r = float(shape.get("radius", "0"))
        angles = np.linspace(0, 2 * np.pi, 33)
        return centre[2] - r, centre[:2] + r * np.column_stack([np.cos(angles), np.sin(angles)])
    elif shape.tag == "cylinder":
        r, half_length = float(shape.get("radius", "0")), float(shape.get("length", "0")) / 2
        angles = np.linspace(0, 2 * np.pi, 33)
        ring = np.column_stack([r * np.cos(angles), r * np.sin(angles), np.zeros_like(angles)])
        corners = np.vstack([ring + [0, 0, half_length], ring - [0, 0, half_length]])
    elif shape.tag == "mesh":
        bounds = _mesh_bounds(_mesh_path(shape))
        if bounds is None:
            return None
        scale = np.array([float(v) for v in (shape.get("scale") or "1 1 1").split()])
        low, high = bounds[0] * scale, bounds[1] * scale
        corners = np.array([[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])])
    else:
        return None
    points = corners @ rotation.T + centre
    return float(points[:, 2].min()), points[:, :2]


def _fix_inertia(link: ET.Element, name: str, moves: bool, source: str, notices: list[str]) -> None:
    inertial = link.find("inertial")
    for tag in ("mass", "inertia", "origin"):  # urdfdom and Gazebo read the first; MuJoCo refuses a repeat
        repeats = inertial.findall(tag)[1:] if inertial is not None else []
        for repeat in repeats:
            inertial.remove(repeat)
        if repeats:
            notices.append(f"link '{name}': <inertial> has {len(repeats) + 1} <{tag}> elements: the first is used, "
                           f"as urdfdom and Gazebo do")
    inertia = inertial.find("inertia") if inertial is not None else None
    mass_element = inertial.find("mass") if inertial is not None else None
    mass = float(mass_element.get("value", "0")) if mass_element is not None else 0.0
    if inertial is None or inertia is None or mass <= 0:
        if moves:
            _inertia_from_collision(link, name, notices)
        return
    names = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    ixx, ixy, ixz, iyy, iyz, izz = (float(inertia.get(key, "0")) for key in names)
    matrix = np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])
    moments, axes = np.linalg.eigh(matrix)
    fixed = np.maximum(moments, MIN_MOMENT)
    order = np.argsort(fixed)
    a, b, c = fixed[order]
    if a + b < c * (1 - 1e-9):  # raise the two smaller moments just enough (MuJoCo checks A + B >= C)
        lift = (c * (1 + 1e-5) - a - b) / 2
        fixed[order[0]] += lift
        fixed[order[1]] += lift
    if np.allclose(fixed, moments, rtol=1e-9, atol=0):
        return
    repaired = axes @ np.diag(fixed) @ axes.T
    for key, value in zip(names, (repaired[0, 0], repaired[0, 1], repaired[0, 2], repaired[1, 1], repaired[1, 2],
                                  repaired[2, 2])):
        inertia.set(key, f"{value:.9g}")
    notices.append(f"link '{name}': inertia's principal moments ({', '.join(f'{m:.3g}' for m in moments)}) kg m^2 "
                   f"break what MuJoCo requires (positive, A + B >= C); raised to "
                   f"({', '.join(f'{m:.3g}' for m in fixed)})")


def _inertia_from_collision(link: ET.Element, name: str, notices: list[str]) -> None:
    """A moving link without mass: its collision geometry's at water's density (what MuJoCo
    assumes for geoms), with the moments of a sphere of its size (a 10 g bead when it has none)."""
    volume, radius = 0.0, 0.0
    for collision in link.findall("collision"):
        geometry = collision.find("geometry")
        shape = next(iter(geometry), None) if geometry is not None else None
        if shape is None:
            continue
        if shape.tag == "box":
            size = [float(v) for v in shape.get("size", "0 0 0").split()]
            volume += float(np.prod(size))
            radius = max(radius, float(np.linalg.norm(size)) / 2)
        elif shape.tag == "cylinder":
            r, length = float(shape.get("radius", "0")), float(shape.get("length", "0"))
            volume += math.pi * r * r * length
            radius = max(radius, r)
        elif shape.tag == "sphere":
            r = float(shape.get("radius", "0"))
            volume += 4 / 3 * math.pi * r**3
            radius = max(radius, r)
    mass = DEFAULT_DENSITY * volume if volume > 0 else 0.01
    radius = radius or 0.01
    moment = 0.4 * mass * radius**2
    for inertial in link.findall("inertial"):
        link.remove(inertial)
    inertial = ET.SubElement(link, "inertial")
    ET.SubElement(inertial, "mass", value=f"{mass:.9g}")
    ET.SubElement(inertial, "inertia", ixx=f"{moment:.9g}", iyy=f"{moment:.9g}", izz=f"{moment:.9g}",
                  ixy="0", ixz="0", iyz="0")
    notices.append(f"link '{name}' moves but has no mass: given {mass:.3g} kg (its collision's volume at "
                   f"{DEFAULT_DENSITY:g} kg/m^3)")
