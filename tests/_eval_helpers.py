"""Shared by the evaluation tests: tiny synthetic cases on the quirks fixture model and tiny test
methods registered under names starting with ``test-``."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from artpose.data import Case
from artpose.geometry import make_pose, random_rotation, transform_points
from artpose.model import ArticulatedObject
from artpose.observation import GroundTruth, Observation
from artpose.pipeline import Estimate
from artpose.registry import register_method


# the evaluator's own case type, so tests exercise what real splits give it
SimpleCase = Case


def make_cases(model: ArticulatedObject, model_path: Path, out_dir: Path, n: int = 3, seed: int = 0,
               points: int = 200, category: str = "quirks") -> list[SimpleCase]:
    """n observations of ``model``: surface samples at a random joint state and a random camera pose."""
    rng = np.random.default_rng(seed)
    cases = []
    out_dir.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        q = model.sample_configuration(rng)
        camera_T_base = make_pose(random_rotation(rng, np.pi), rng.uniform(-0.2, 0.2, 3) + [0, 0, 2.0])
        base_pts, part_idx = model.sample_surface(points, seed=seed + i, q=q)
        link_names = list(model.link_names)
        labels = np.array([link_names.index(model.parts[p].frame_link) for p in part_idx])
        obs = Observation(transform_points(camera_T_base, base_pts), labels, link_names)
        base_T = model.forward_kinematics(q)
        truth = GroundTruth({n_: camera_T_base @ T for n_, T in base_T.items()}, model.joint_dict(q),
                            {"category": category, "instance": model.name, "view": i})
        case_id = f"{category}_{i:03d}"
        obs.save(out_dir / f"{case_id}.npz")
        truth.save(out_dir / f"{case_id}.gt.json")
        cases.append(SimpleCase(case_id, "test", category, model.name, model_path, out_dir / f"{case_id}.npz",
                                out_dir / f"{case_id}.gt.json"))
    return cases


class InitMethod:
    """Returns the initial root pose and zero joint states: its errors are the protocol's perturbation."""

    name = "test-init"

    def estimate(self, model, observation):
        if observation.init_root_pose is None:
            from artpose.errors import RegistrationError

            raise RegistrationError("test-init: expected an initial root pose")
        base_T = model.forward_kinematics(None)
        return Estimate(self.name, {n: observation.init_root_pose @ T for n, T in base_T.items()},
                        model.joint_dict(model.zero_configuration()))


class ShiftedInitMethod(InitMethod):
    """The init moved by ``shift`` metres along the camera's x axis (a method with an option)."""

    name = "test-shift"

    def __init__(self, shift: float = 0.0):
        self.shift = float(shift)

    def estimate(self, model, observation):
        est = super().estimate(model, observation)
        for pose in est.camera_T_link.values():
            pose[0, 3] += self.shift
        return est


class RaisingMethod:
    name = "test-raise"

    def estimate(self, model, observation):
        raise ValueError("test-raise always fails")


class CentroidMethod:
    """Global: identity rotation at the observed centroid (bad, but deterministic)."""

    name = "test-centroid"

    def estimate(self, model, observation):
        root = make_pose(None, observation.points.mean(0))
        base_T = model.forward_kinematics(None)
        return Estimate(self.name, {n: root @ T for n, T in base_T.items()}, model.joint_dict(model.zero_configuration()))


def register_test_methods() -> None:
    register_method("test-init", InitMethod, "returns the init (tests)")
    register_method("test-raise", RaisingMethod, "always raises (tests)")
    register_method("test-shift", ShiftedInitMethod, "the init shifted along x by the option shift (tests)")
    register_method("test-centroid", CentroidMethod, "centroid, identity rotation (tests)", global_mode=True)


_TINY_SPLITS: dict[str, Path] = {}


def tiny_split(tmp_path_factory, categories=("oven", "dishwasher")) -> Path:
    """A benchmark folder of 2 categories x 1 instance x 2 views (256 points), made once per session."""
    from artpose.data import make_split

    key = f"{tmp_path_factory.getbasetemp()}:{','.join(categories)}"
    if key not in _TINY_SPLITS:
        out = tmp_path_factory.mktemp("tiny_split")
        make_split(out, list(categories), instances=1, views=2, seed=0, max_points=256)
        _TINY_SPLITS[key] = out
    return _TINY_SPLITS[key]


def strip_times(records):
    """Records without their time fields (what must be identical between equal runs)."""
    out = []
    for rec in records:
        rec = {k: v for k, v in rec.items() if k not in ("time_s", "eval_time_s", "method_setup_s")}
        if "estimate" in rec:
            rec["estimate"] = {k: v for k, v in rec["estimate"].items() if k != "time_s"}
        out.append(rec)
    return out
