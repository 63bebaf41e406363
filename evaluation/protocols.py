"""Evaluation protocols: what a method is given besides the points.

- ``refine``: an initial root pose perturbed from the truth, a random rotation up to
  ``max_angle_deg`` and a translation up to ``max_translation_frac`` of the object diagonal; joint
  states start unknown. The perturbation of a case derives from (seed, case id) only, never from
  worker order, so the same seed gives the same initial poses.
- ``global``: no initial pose; only methods registered with ``global_mode`` can run.
- ``global-up``: no initial pose, but the up direction a robot would know: ``up`` = the true
  direction of the model's up axis (+z of the root link) in the camera frame, tilted by exactly
  ``up_tilt_deg`` degrees about a horizontal axis drawn from (seed, case id); global-mode methods
  only (those without a gravity-aware mode ignore ``up``).

Either protocol gives the points with their part labels (``labels="given"``) or withholds them
(``labels="none"``: the method must label the points itself and report ``point_links``).
"""
from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from artpose.errors import ConfigError
from artpose.geometry import axis_angle_matrix, perturb_pose
from artpose.observation import Observation

__all__ = ["Protocol", "PROTOCOLS", "GLOBAL_PROTOCOLS", "PROTOCOL_GROUPS", "case_rng", "parse_protocols",
           "protocol_order", "root_problems", "tilted_up"]

PROTOCOLS = ("refine", "global", "global-up")
#: the protocols without an initial pose: only global-mode methods run under them
GLOBAL_PROTOCOLS = ("global", "global-up")
#: names of protocol groups parse_protocols accepts beside the protocols' own
PROTOCOL_GROUPS = {"both": ("refine", "global"), "all": PROTOCOLS}
#: what a protocol does with the observation's part labels: hands them on, or withholds them
LABEL_MODES = ("given", "none")


def _real(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def case_rng(seed: int, case_id: str) -> np.random.Generator:
    """A generator fixed by (seed, case id): a stable hash, not Python's salted ``hash``."""
    digest = hashlib.sha256(case_id.encode("utf-8")).digest()
    return np.random.default_rng(np.random.SeedSequence([int(seed), *np.frombuffer(digest[:16], dtype=np.uint32)]))


@dataclass(frozen=True)
class Protocol:
    """One protocol with its settings (degrees and fraction of the diagonal, as reported):
    ``max_angle_deg`` and ``max_translation_frac`` bound the refine init's error, ``up_tilt_deg``
    is the global-up protocol's error of the up direction (degrees)."""

    name: str = "refine"
    max_angle_deg: float = 30.0
    max_translation_frac: float = 0.05
    seed: int = 0
    labels: str = "given"
    up_tilt_deg: float = 3.0

    def __post_init__(self) -> None:
        if self.labels not in LABEL_MODES:
            raise ConfigError(f"labels {self.labels!r}: expected one of {', '.join(LABEL_MODES)}")
        if self.name not in PROTOCOLS:
            raise ConfigError(f"protocol {self.name!r}: expected one of {', '.join(PROTOCOLS)}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ConfigError(f"seed: expected an integer >= 0, got {self.seed!r}")
        if not _real(self.max_angle_deg) or not 0.0 <= self.max_angle_deg <= 180.0:
            raise ConfigError(f"max_angle_deg: expected a number of degrees in [0, 180], got {self.max_angle_deg!r}")
        if not _real(self.max_translation_frac) or not 0.0 <= self.max_translation_frac < math.inf:
            raise ConfigError("max_translation_frac: expected a finite fraction of the object diagonal >= 0, got "
                              f"{self.max_translation_frac!r}")
        if not _real(self.up_tilt_deg) or not 0.0 <= self.up_tilt_deg <= 90.0:
            raise ConfigError(f"up_tilt_deg: expected a number of degrees in [0, 90], got {self.up_tilt_deg!r}")

    @property
    def needs_global_mode(self) -> bool:
        return self.name in GLOBAL_PROTOCOLS

    def initial_root_pose(self, case_id: str, camera_T_root: np.ndarray, diagonal_m: float) -> np.ndarray | None:
        """The init given to the method for this case (None under the global protocols)."""
        if self.needs_global_mode:
            return None
        rng = case_rng(self.seed, case_id)
        return perturb_pose(np.asarray(camera_T_root, dtype=float), rng, np.radians(self.max_angle_deg),
                            self.max_translation_frac * diagonal_m)

    def prepare(self, case_id: str, observation: Observation, camera_T_root: np.ndarray,
                diagonal_m: float) -> Observation:
        """The observation a method sees under this protocol (a copy; points unchanged, labels
        withheld under ``labels="none"``, ``up`` given under ``global-up``: :func:`tilted_up`)."""
        seen = replace(observation, init_root_pose=self.initial_root_pose(case_id, camera_T_root, diagonal_m))
        if self.name == "global-up":
            seen = replace(seen, up=tilted_up(camera_T_root, self.up_tilt_deg, case_rng(self.seed, case_id)),
                           model_up=None)
        if self.labels == "none":
            return replace(seen, labels=None, link_names=None)
        return seen

    def to_json(self) -> dict[str, Any]:
        """The settings as a dict (``labels`` only when withheld and ``up_tilt_deg`` only under
        ``global-up``, so the other protocols keep the settings their run folders hold)."""
        out = asdict(self)
        if self.labels == "given":
            del out["labels"]
        if self.name != "global-up":
            del out["up_tilt_deg"]
        return out


def tilted_up(camera_T_root: np.ndarray, tilt_deg: float, rng: np.random.Generator,
              model_up: np.ndarray | None = None) -> np.ndarray:
    """The unit up direction (camera frame) of the root link's ``model_up`` (None: +z) at the
    pose ``camera_T_root``, turned by ``tilt_deg`` degrees about a horizontal axis (perpendicular to
    the true up) at an angle drawn from ``rng``."""
    axis_up = np.array([0.0, 0.0, 1.0]) if model_up is None else np.asarray(model_up, dtype=float)
    true_up = np.asarray(camera_T_root, dtype=float)[:3, :3] @ (axis_up / np.linalg.norm(axis_up))
    helper = np.eye(3)[int(np.argmin(np.abs(true_up)))]  # the camera axis least along the up direction
    first = np.cross(true_up, helper)
    first /= np.linalg.norm(first)
    second = np.cross(true_up, first)
    angle = rng.uniform(0.0, 2.0 * np.pi)
    axis = np.cos(angle) * first + np.sin(angle) * second
    up = axis_angle_matrix(axis, np.radians(tilt_deg)) @ true_up
    return up / np.linalg.norm(up)


def parse_protocols(text: str) -> list[str]:
    """A protocol name, a group (``both``: refine and global; ``all``: every protocol) or a
    comma list of names -> list of protocol names."""
    if text in PROTOCOL_GROUPS:
        return list(PROTOCOL_GROUPS[text])
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [n for n in names if n not in PROTOCOLS]
    if bad or not names:
        raise ConfigError(f"--protocol {text!r}: expected {', '.join(PROTOCOLS)}, {', '.join(PROTOCOL_GROUPS)} "
                          "or a comma list of them")
    return names


def protocol_order(protocols: Sequence[str]) -> list[str]:
    """``protocols`` in report order: the known ones as in PROTOCOLS, then the rest alphabetically."""
    return [p for p in PROTOCOLS if p in protocols] + sorted(set(protocols) - set(PROTOCOLS))


def root_problems(split_dir, split: str | None = "test", source_points: int = 1024, min_target: int = 16, seed: int = 0,
                  with_normals: bool = False):
    """Root-part registration problems of a benchmark split under the refine protocol: yields
    (case, source, target, camera_T_root, object diagonal, init) for every case with at least
    ``min_target`` observed root points. source = the root part's mesh sampled with
    ``source_points`` points (seeded by (seed + 1, case id)), target = the observed points labelled
    with the root part's links, init = ``Protocol("refine", seed)``'s initial root pose.
    ``with_normals``: a seventh item, the source points' unit normals (their triangles')."""
    from artpose.data import load_split

    protocol = Protocol("refine", seed=seed)
    for case in load_split(split_dir, split=split):
        model, observation, truth = case.load_model(), case.load_observation(), case.load_ground_truth()
        root = model.root_part
        labels = [observation.link_names.index(n) for n in root.links if n in observation.link_names]
        target = observation.points[np.isin(observation.labels, labels)]
        if len(target) < min_target:
            continue
        source, normals = root.mesh.sample_with_normals(source_points, case_rng(seed + 1, case.id))
        camera_T_root = np.asarray(truth.camera_T_link[root.frame_link], dtype=float)
        problem = (case, source, target, camera_T_root, model.diagonal,
                   protocol.initial_root_pose(case.id, camera_T_root, model.diagonal))
        yield (*problem, normals) if with_normals else problem
