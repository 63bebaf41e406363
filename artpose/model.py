"""ArticulatedObject: links, rigid parts, joints and forward kinematics.

A *link* is a URDF link; a *part* is a set of links joined by fixed joints, which move as one rigid
body. A part's frame is the frame of its *frame link*, the part's link nearest the root. Joint
states are radians (revolute, continuous) or metres (prismatic), 0 = the modelled configuration.
Forward kinematics gives ``base_T_link`` where ``base`` is the URDF root link.
"""
from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from artpose.errors import ModelError
from artpose.geometry import axis_angle_matrix, make_pose, transform_points

__all__ = ["JointType", "Joint", "Mesh", "Link", "Part", "ArticulatedObject"]


class JointType(str, enum.Enum):
    REVOLUTE = "revolute"
    CONTINUOUS = "continuous"
    PRISMATIC = "prismatic"
    FIXED = "fixed"


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh: vertices (V, 3) metres, faces (F, 3) vertex indices."""

    vertices: np.ndarray
    faces: np.ndarray

    @staticmethod
    def empty() -> "Mesh":
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))

    @property
    def triangle_areas(self) -> np.ndarray:
        tri = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)

    @property
    def is_empty(self) -> bool:
        return len(self.faces) == 0

    def transformed(self, a_T_mesh: np.ndarray) -> "Mesh":
        return Mesh(transform_points(a_T_mesh, self.vertices), self.faces)

    @staticmethod
    def concatenate(meshes: Sequence["Mesh"]) -> "Mesh":
        meshes = [m for m in meshes if not m.is_empty]
        if not meshes:
            return Mesh.empty()
        offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
        return Mesh(
            np.concatenate([m.vertices for m in meshes]),
            np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]).astype(np.int64),
        )

    def sample_with_normals(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """n points uniformly over the surface (area-weighted triangles, uniform barycentrics) and
        the unit normals of their triangles (sign as the mesh winds them); (0, 3) arrays for an
        empty or zero-area mesh."""
        if self.is_empty or n <= 0:
            return np.zeros((0, 3)), np.zeros((0, 3))
        areas = self.triangle_areas
        total = areas.sum()
        if total <= 0:
            return np.zeros((0, 3)), np.zeros((0, 3))
        tri = rng.choice(len(areas), size=n, p=areas / total)
        u, v = rng.random(n), rng.random(n)
        flip = u + v > 1.0
        u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
        corners = self.vertices[self.faces[tri]]
        e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
        normals = np.cross(e1, e2)
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        return corners[:, 0] + u[:, None] * e1 + v[:, None] * e2, normals

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n points uniformly over the surface (see :meth:`sample_with_normals`)."""
        return self.sample_with_normals(n, rng)[0]

    def __repr__(self) -> str:
        return f"Mesh(vertices={len(self.vertices)}, faces={len(self.faces)})"


#: largest joint limit taken as physical (metres or radians)
LIMIT_MAX = 1e6


@dataclass(frozen=True)
class Joint:
    """A URDF joint. ``parent_T_joint`` is its <origin>; ``axis`` a unit vector in the joint frame;
    limits in radians or metres (None where the URDF gives none, e.g. continuous joints)."""

    name: str
    type: JointType
    parent: str
    child: str
    parent_T_joint: np.ndarray
    axis: np.ndarray
    lower: float | None = None
    upper: float | None = None

    def __post_init__(self) -> None:
        if self.type in ("revolute", "continuous", "prismatic"):
            axis = np.asarray(self.axis, dtype=float).reshape(-1)
            norm = float(np.linalg.norm(axis)) if axis.shape == (3,) else 0.0
            if not np.isfinite(norm) or norm < 1e-9:
                raise ModelError(f"joint {self.name!r}: expected a finite, non-zero 3-vector axis, got {self.axis!r}")
            object.__setattr__(self, "axis", axis / norm)  # a longer axis would scale the motion, not only turn it
        if self.type in ("revolute", "prismatic"):
            limits = (self.lower, self.upper)
            if self.type == "prismatic" and None in limits:
                # A slide has no natural range: scanning an invented one (say +-1 m) is wrong for a
                # 5 cm drawer and for a 3 m gate alike. URDF requires the limits as well.
                raise ModelError(f"joint {self.name!r}: expected lower and upper limits (metres) for a prismatic "
                                 f"joint, got lower={self.lower}, upper={self.upper}")
            if (limits[0] is None) != (limits[1] is None):
                raise ModelError(f"joint {self.name!r}: expected both limits or neither (a revolute joint without "
                                 f"limits turns a whole circle), got lower={self.lower}, upper={self.upper}")
            if None not in limits:
                lower, upper = float(limits[0]), float(limits[1])
                if not (np.isfinite(lower) and np.isfinite(upper) and lower <= upper):
                    raise ModelError(f"joint {self.name!r}: expected finite limits with lower <= upper, "
                                     f"got lower={self.lower}, upper={self.upper}")
                if max(abs(lower), abs(upper)) > LIMIT_MAX:  # a "limit" meaning "none": sampling it overflows
                    unit = "m" if self.type == "prismatic" else "rad"
                    raise ModelError(f"joint {self.name!r}: expected physical limits (|limit| <= {LIMIT_MAX:g} {unit}; "
                                     f"an unlimited turn is a continuous joint), got lower={lower}, upper={upper}")

    @property
    def movable(self) -> bool:
        return self.type is not JointType.FIXED

    @property
    def is_angular(self) -> bool:
        return self.type in (JointType.REVOLUTE, JointType.CONTINUOUS)

    @property
    def range(self) -> tuple[float, float]:
        """(lower, upper) of the joint state; continuous joints and revolute ones without limits give [-pi, pi]."""
        if self.type is JointType.FIXED:
            return (0.0, 0.0)
        if self.type is JointType.CONTINUOUS or self.lower is None or self.upper is None:
            return (-np.pi, np.pi)
        return (float(self.lower), float(self.upper))

    @property
    def is_circular(self) -> bool:
        """States are angles on a whole circle: a continuous joint, or an angular one without limits."""
        return self.is_angular and not self.bounded

    @property
    def bounded(self) -> bool:
        return self.type in (JointType.REVOLUTE, JointType.PRISMATIC) and self.lower is not None

    def clip(self, q: np.ndarray | float) -> np.ndarray:
        if not self.bounded:
            return np.asarray(q, dtype=float)
        lo, hi = self.range
        return np.clip(q, lo, hi)

    def motion(self, q: np.ndarray | float) -> np.ndarray:
        """joint_T_child for states q (...,) -> (..., 4, 4)."""
        q = np.asarray(q, dtype=float)
        if self.is_angular:
            return make_pose(axis_angle_matrix(self.axis, q), None)
        if self.type is JointType.PRISMATIC:
            return make_pose(None, q[..., None] * self.axis)
        return np.broadcast_to(np.eye(4), (*q.shape, 4, 4)).copy()

    def __repr__(self) -> str:
        return f"Joint({self.name!r}, {self.type.value}, {self.parent!r} -> {self.child!r}, range={self.range})"


@dataclass
class Link:
    """A URDF link; ``mesh`` merges all its visuals, expressed in the link frame (metres)."""

    name: str
    mesh: Mesh = field(default_factory=Mesh.empty)

    def __repr__(self) -> str:
        return f"Link({self.name!r}, {self.mesh!r})"


@dataclass(frozen=True)
class Part:
    """Links moving as one rigid body. ``frame_link`` is the link whose frame is the part frame;
    ``joint`` is the movable joint that moves the part (None for the root part); ``mesh`` is the
    merged mesh of its links in the part frame."""

    index: int
    frame_link: str
    links: tuple[str, ...]
    joint: str | None
    mesh: Mesh

    @property
    def name(self) -> str:
        return self.frame_link

    def __repr__(self) -> str:
        return f"Part({self.index}, {self.frame_link!r}, links={list(self.links)}, joint={self.joint!r})"


class ArticulatedObject:
    """A kinematic tree of links and joints with rigid parts and forward kinematics.

    ``links`` and ``movable_joints`` are in topological order (root first, a parent before its
    children), which also fixes the order of joint-state vectors ``q`` (J,).
    """

    def __init__(self, name: str, links: Sequence[Link], joints: Sequence[Joint], category: str = ""):
        self.name = name
        self.category = category
        link_by_name = {link.name: link for link in links}
        if len(link_by_name) != len(links):
            raise ModelError(f"{name}: expected unique link names, got duplicates")
        self._check_tree(name, link_by_name, joints)
        self.joints: dict[str, Joint] = {}
        children: dict[str, list[Joint]] = {n: [] for n in link_by_name}
        for joint in joints:
            children[joint.parent].append(joint)
        child_links = {j.child for j in joints}
        self.root_link = next(n for n in link_by_name if n not in child_links)
        # breadth-first order from the root: parents before children
        order, self.parent_joint = [self.root_link], {self.root_link: None}
        for link_name in order:
            for joint in children[link_name]:
                order.append(joint.child)
                self.joints[joint.name] = joint
                self.parent_joint[joint.child] = joint
        self.links: dict[str, Link] = {n: link_by_name[n] for n in order}
        self.link_names: list[str] = order
        self.movable_joints: list[Joint] = [j for j in self.joints.values() if j.movable]
        self.joint_names: list[str] = [j.name for j in self.movable_joints]
        self.joint_index = {n: i for i, n in enumerate(self.joint_names)}
        self._build_parts()

    # ------------------------------------------------------------------ structure
    @staticmethod
    def _check_tree(name: str, link_by_name: Mapping[str, Link], joints: Sequence[Joint]) -> None:
        seen = set()
        for joint in joints:
            if joint.name in seen:
                raise ModelError(f"{name}: expected unique joint names, {joint.name!r} appears twice")
            seen.add(joint.name)
            for end in (joint.parent, joint.child):
                if end not in link_by_name:
                    raise ModelError(f"{name}: joint {joint.name!r} names link {end!r}, which is not defined")
        parents: dict[str, str] = {}
        for joint in joints:
            if joint.child in parents:
                raise ModelError(f"{name}: expected a tree, link {joint.child!r} has two parent joints")
            parents[joint.child] = joint.parent
        roots = [n for n in link_by_name if n not in parents]
        # walk up from every link: a cycle never reaches a root
        for start in link_by_name:
            node, steps = start, 0
            while node in parents:
                node, steps = parents[node], steps + 1
                if steps > len(link_by_name):
                    raise ModelError(f"{name}: expected a tree, the joints form a cycle through link {start!r}")
        if len(roots) != 1:
            raise ModelError(f"{name}: expected exactly one root link, found {len(roots)}: {sorted(roots)}")

    def _build_parts(self) -> None:
        part_frame: dict[str, str] = {}
        frame_T_link: dict[str, np.ndarray] = {}
        for link_name in self.link_names:
            joint = self.parent_joint[link_name]
            if joint is None or joint.movable:
                part_frame[link_name] = link_name
                frame_T_link[link_name] = np.eye(4)
            else:
                frame = part_frame[joint.parent]
                part_frame[link_name] = frame
                frame_T_link[link_name] = frame_T_link[joint.parent] @ joint.parent_T_joint
        frames = [n for n in self.link_names if part_frame[n] == n]
        self.parts: list[Part] = []
        for index, frame in enumerate(frames):
            members = tuple(n for n in self.link_names if part_frame[n] == frame)
            mesh = Mesh.concatenate([self.links[n].mesh.transformed(frame_T_link[n]) for n in members])
            joint = self.parent_joint[frame]
            self.parts.append(Part(index, frame, members, None if joint is None else joint.name, mesh))
        self.part_of_link: dict[str, int] = {n: frames.index(part_frame[n]) for n in self.link_names}
        self.frame_T_link = frame_T_link
        self.part_of_joint = {p.joint: p.index for p in self.parts if p.joint is not None}

    @property
    def root_part(self) -> Part:
        return self.parts[0]

    @property
    def num_joints(self) -> int:
        return len(self.movable_joints)

    def parent_part(self, part: Part) -> int | None:
        """Index of the part a part hangs from (None for the root)."""
        if part.joint is None:
            return None
        return self.part_of_link[self.joints[part.joint].parent]

    # ------------------------------------------------------------------ joint states
    def zero_configuration(self) -> np.ndarray:
        return np.zeros(self.num_joints)

    def configuration(self, joints: Mapping[str, float] | np.ndarray | None) -> np.ndarray:
        """Joint-state vector (J,) from a dict {joint: value} (missing joints 0), an array, or None."""
        if joints is None:
            return self.zero_configuration()
        if isinstance(joints, Mapping):
            unknown = set(joints) - set(self.joint_index)
            if unknown:
                raise ModelError(f"{self.name}: expected movable joints {self.joint_names}, got unknown {sorted(unknown)}")
            q = self.zero_configuration()
            for name, value in joints.items():
                q[self.joint_index[name]] = float(value)
            return q
        q = np.asarray(joints, dtype=float)
        if q.shape[-1:] != (self.num_joints,):
            raise ModelError(f"{self.name}: expected {self.num_joints} joint states, got shape {q.shape}")
        return q

    def joint_dict(self, q: np.ndarray) -> dict[str, float]:
        return {name: float(v) for name, v in zip(self.joint_names, np.asarray(q, dtype=float))}

    def joint_ranges(self) -> np.ndarray:
        """(J, 2) lower/upper of every movable joint (continuous: [-pi, pi])."""
        return np.array([j.range for j in self.movable_joints]).reshape(-1, 2)

    def sample_configuration(self, rng: np.random.Generator) -> np.ndarray:
        ranges = self.joint_ranges()
        return rng.uniform(ranges[:, 0], ranges[:, 1]) if len(ranges) else self.zero_configuration()

    # ------------------------------------------------------------------ kinematics
    def forward_kinematics(self, q: Mapping[str, float] | np.ndarray | None = None) -> dict[str, np.ndarray]:
        """base_T_link for every link; q (J,) gives (4,4) poses, q (B, J) gives (B, 4, 4)."""
        q = self.configuration(q)
        batch = q.shape[:-1]
        base_T = {self.root_link: np.broadcast_to(np.eye(4), (*batch, 4, 4)).copy()}
        for link_name in self.link_names[1:]:
            joint = self.parent_joint[link_name]
            parent_T_child = joint.parent_T_joint
            if joint.movable:
                parent_T_child = parent_T_child @ joint.motion(q[..., self.joint_index[joint.name]])
            base_T[link_name] = base_T[joint.parent] @ parent_T_child
        return base_T

    def forward_kinematics_array(self, q: np.ndarray | None = None) -> np.ndarray:
        """base_T_link stacked in link order: (L, 4, 4) or (B, L, 4, 4)."""
        base_T = self.forward_kinematics(q)
        return np.stack([base_T[n] for n in self.link_names], axis=-3)

    def part_poses(self, q: Mapping[str, float] | np.ndarray | None = None) -> list[np.ndarray]:
        """base_T_part (the part's frame link) for every part, in part order."""
        base_T = self.forward_kinematics(q)
        return [base_T[p.frame_link] for p in self.parts]

    # ------------------------------------------------------------------ geometry
    def part_mesh_in_base(self, q: np.ndarray | None = None) -> list[Mesh]:
        return [p.mesh.transformed(T) for p, T in zip(self.parts, self.part_poses(q))]

    def sample_part_points(self, n_per_part: int, seed: int = 0) -> list[np.ndarray]:
        """Surface points of every part in its own part frame (n per part; empty for parts without
        geometry), seeded."""
        rng = np.random.default_rng(seed)
        return [p.mesh.sample(n_per_part, rng) for p in self.parts]

    def sample_surface(
        self, n: int, seed: int = 0, q: Mapping[str, float] | np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """n points over the whole object surface at configuration q (base frame), area-weighted
        across parts; returns (points (n, 3), part index per point (n,))."""
        rng = np.random.default_rng(seed)
        areas = np.array([p.mesh.triangle_areas.sum() if not p.mesh.is_empty else 0.0 for p in self.parts])
        if areas.sum() <= 0:
            raise ModelError(f"{self.name}: expected at least one part with surface area, found none")
        counts = rng.multinomial(n, areas / areas.sum())
        poses = self.part_poses(q)
        points, labels = [], []
        for part, count, base_T_part in zip(self.parts, counts, poses):
            pts = part.mesh.sample(int(count), rng)
            points.append(transform_points(base_T_part, pts))
            labels.append(np.full(len(pts), part.index))
        return np.concatenate(points), np.concatenate(labels)

    @property
    def diagonal(self) -> float:
        """Bounding-box diagonal (metres) of the object at the zero configuration."""
        if not hasattr(self, "_diagonal"):
            verts = [m.vertices for m in self.part_mesh_in_base() if not m.is_empty]
            if not verts:
                raise ModelError(f"{self.name}: expected geometry, the object has no mesh")
            allv = np.concatenate(verts)
            self._diagonal = float(np.linalg.norm(allv.max(0) - allv.min(0)))
        return self._diagonal

    def __repr__(self) -> str:
        return (
            f"ArticulatedObject({self.name!r}, links={len(self.links)}, parts={len(self.parts)}, "
            f"joints={[f'{j.name}:{j.type.value}' for j in self.movable_joints]})"
        )
