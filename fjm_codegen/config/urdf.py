"""The kinematic chain of a URDF arm, read once when the config is loaded.

The chain runs from the URDF's root link to the ``tip`` frame (a link name).
Its revolute (and continuous) joints are the arm's joints, in order from the
root. Everything that does not move relative to a chain link is merged into
it: links attached by fixed joints, and joints off the chain (such as a
gripper's fingers), which are held at zero. A prismatic, floating or planar
joint on the chain is refused. Mesh files are never opened.

The result, :class:`Chain`, holds plain tuples (it is hashable and compares by
value): for each joint the fixed placement of its frame in the previous
joint's frame (rotation and translation), its unit axis, and the merged rigid
body carried by it (mass, centre of mass and inertia about the centre, in the
joint's frame); and the placement of the tip frame in the last joint's frame.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from xml.etree import ElementTree
from pathlib import Path

import numpy as np

Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
Vector3 = tuple[float, float, float]


class UrdfError(ValueError):
    """A URDF that cannot describe the arm; the config turns it into a ConfigError naming the file or field."""

    def __init__(self, where: str, message: str):
        super().__init__(message)
        self.where = where


@dataclass(frozen=True)
class ChainJoint:
    """One revolute joint of the chain and the rigid body that turns with it.

    Attributes
    ----------
    name : str
        The URDF joint's name.
    rotation, translation : tuple
        Placement of this joint's frame in the previous joint's frame (the
        root frame for the first joint) at zero angle: ``x_prev = R x + p``.
    axis : tuple
        Unit rotation axis in this joint's frame.
    mass : float
        Mass of everything rigidly attached to the joint's child link, kg.
    com : tuple
        Its centre of mass in the joint's frame, m.
    inertia : tuple
        Its inertia about that centre, in the joint's frame axes, kg m^2 (3 x 3).
    """

    name: str
    rotation: Matrix3
    translation: Vector3
    axis: Vector3
    mass: float
    com: Vector3
    inertia: Matrix3


@dataclass(frozen=True)
class Chain:
    """The arm's joints from the root to the tip, and the tip frame's placement in the last joint's frame."""

    root: str
    tip: str
    joints: tuple[ChainJoint, ...]
    tip_rotation: Matrix3
    tip_translation: Vector3
    #: the names of the joints off the chain that are held at zero
    locked: tuple[str, ...] = ()

    @property
    def n(self) -> int:
        return len(self.joints)

    def digest(self) -> str:
        """12 hex digits identifying the chain's numbers (a generated header records it; verify compares)."""
        import hashlib

        return hashlib.sha256(repr((self.joints, self.tip_rotation, self.tip_translation)).encode()).hexdigest()[:12]

    def lengths(self) -> tuple[float, ...]:
        """Distance from each joint to the next (to the tip for the last): the arm's reach is at most their sum."""
        out = [math.hypot(*j.translation) for j in self.joints[1:]]
        out.append(math.hypot(*self.tip_translation))
        return tuple(out)


def _tup(a) -> tuple:
    a = np.asarray(a, dtype=float)
    return tuple(_tup(r) for r in a) if a.ndim > 1 else tuple(float(v) for v in a)


def read_chain(path: Path, tip: str) -> Chain:
    """Read the chain from the URDF at ``path``'s root link to the link ``tip``.

    Raises :class:`UrdfError` (``where`` names the file or ``arm.tip``) for a file
    that is missing or not a URDF, a tip that is no link of it, or a chain joint
    that is not revolute.
    """
    import yourdfpy

    where = str(path.name)
    if not path.is_file():
        raise UrdfError(where, "URDF file does not exist")
    try:
        root_tag = ElementTree.parse(path).getroot().tag
    except ElementTree.ParseError as exc:
        raise UrdfError(where, f"not XML ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UrdfError(where, f"cannot read the URDF file ({exc.__class__.__name__})") from None
    if root_tag != "robot":
        raise UrdfError(where, f"not a URDF (its root element is <{root_tag}>, not <robot>)")
    quiet = logging.getLogger("yourdfpy")
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)  # its own reports of what it cannot read would be extra lines
    try:
        robot = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=False,
                                   build_collision_scene_graph=False, load_collision_meshes=False)
    except Exception as exc:  # a <robot> whose contents the URDF schema does not allow
        message = (str(exc).splitlines() or [""])[0][:120]
        raise UrdfError(where, f"not a readable URDF ({exc.__class__.__name__}: {message})") from None
    finally:
        quiet.setLevel(level)
    links = {link.name: link for link in robot.robot.links}
    joints = list(robot.robot.joints)
    if not links:
        raise UrdfError(where, "not a readable URDF (it has no links)")
    for j in joints:
        for end in (j.parent, j.child):
            if end not in links:
                raise UrdfError(where, f"joint '{j.name}' names the link '{end}', which the URDF does not define")
    if tip not in links:
        raise UrdfError("arm.tip", f"'{tip}' is no link of {where} (links: {', '.join(sorted(links))[:200]})")
    by_child = {j.child: j for j in joints}
    children: dict[str, list] = {}
    for j in joints:
        children.setdefault(j.parent, []).append(j)
    roots = [name for name in links if name not in by_child]
    if len(roots) != 1:
        raise UrdfError(where, f"a URDF arm needs one root link, found {len(roots)}")
    root = roots[0]
    path_joints = []
    link = tip
    while link != root:
        j = by_child[link]
        path_joints.append(j)
        link = j.parent
    path_joints.reverse()
    for j in path_joints:
        if j.type not in ("revolute", "continuous", "fixed"):
            raise UrdfError(where, f"joint '{j.name}' on the chain to '{tip}' is {j.type}; only revolute "
                                   "(and continuous) joints can be elastic joints")
    on_chain = {j.name for j in path_joints}

    def origin(j) -> np.ndarray:
        return np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float)

    def body(link_name: str, skip: str | None) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """(mass, com, inertia) in ``link_name``'s frame of it and every link rigidly attached at zero."""
        out = []
        inertial = links[link_name].inertial
        if inertial is not None and inertial.mass:
            T = np.eye(4) if inertial.origin is None else np.asarray(inertial.origin, dtype=float)
            inertia = np.zeros((3, 3)) if inertial.inertia is None else np.asarray(inertial.inertia, dtype=float)
            out.append((float(inertial.mass), T[:3, 3].copy(), T[:3, :3] @ inertia @ T[:3, :3].T))
        for j in children.get(link_name, []):
            if j.name == skip:
                continue
            T = origin(j)  # a fixed joint, or a joint off the chain held at zero
            for m, c, inertia in body(j.child, None):
                out.append((m, T[:3, :3] @ c + T[:3, 3], T[:3, :3] @ inertia @ T[:3, :3].T))
        return out

    revolute = [j for j in path_joints if j.type != "fixed"]
    if not revolute:
        raise UrdfError(where, f"the chain from '{root}' to '{tip}' has no revolute joint")
    # the fixed placements between joints, accumulated
    chain_joints = []
    T = np.eye(4)  # the placement of the next frame in the last revolute joint's frame (the root's at first)
    for j in path_joints:
        T = T @ origin(j)
        if j.type != "fixed":
            chain_joints.append((j, T))
            T = np.eye(4)
    tip_T = T  # the last joint's frame to the tip frame
    out = []
    for index, (j, placement) in enumerate(chain_joints):
        nxt = revolute[index + 1].name if index + 1 < len(revolute) else None
        # the links from j's child down to (excluding) the next chain joint, through fixed joints
        parts = _chain_body(j, nxt, by_child, children, body, origin, on_chain)
        mass = sum(m for m, _, _ in parts)
        if mass > 0:
            com = sum(m * c for m, c, _ in parts) / mass
            inertia = sum(I + m * (float(d @ d) * np.eye(3) - np.outer(d, d))
                          for m, c, I in parts for d in [c - com])
        else:
            com, inertia = np.zeros(3), np.zeros((3, 3))
        axis = np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=float)
        norm = float(np.linalg.norm(axis))
        if not norm > 0:
            raise UrdfError(where, f"joint '{j.name}' has an axis of zero length")
        out.append(ChainJoint(name=j.name, rotation=_tup(placement[:3, :3]), translation=_tup(placement[:3, 3]),
                              axis=_tup(axis / norm), mass=float(mass), com=_tup(com),
                              inertia=_tup(0.5 * (inertia + np.asarray(inertia).T))))
    locked = tuple(sorted(j.name for j in joints if j.type != "fixed" and j.name not in on_chain))
    return Chain(root=root, tip=tip, joints=tuple(out), tip_rotation=_tup(tip_T[:3, :3]),
                 tip_translation=_tup(tip_T[:3, 3]), locked=locked)


def _chain_body(j, nxt, by_child, children, body, origin, on_chain):
    """Bodies carried by chain joint ``j``: its child link, and fixed chain links up to the joint ``nxt``."""
    parts = []
    T = np.eye(4)
    link = j.child
    while True:
        on = [c for c in children.get(link, []) if c.name in on_chain]
        skip = on[0].name if on else None
        for m, c, inertia in body(link, skip):
            parts.append((m, T[:3, :3] @ c + T[:3, 3], T[:3, :3] @ inertia @ T[:3, :3].T))
        if not on or on[0].name == nxt or on[0].type != "fixed":
            return parts
        T = T @ origin(on[0])
        link = on[0].child
