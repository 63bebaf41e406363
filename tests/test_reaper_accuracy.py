"""Accuracy regression of the shipped ReAPER checkpoint on objects no training run has seen.

Root part, refine protocol, one instance of each of the 7 categories drawn with seed 7 (the
built-in benchmark and training use seed 0) x 2 views x protocol seeds 0-2 = 42 registrations,
8192 source points with their mesh normals (what the ``reaper*`` methods give the registrar), and
the same points alone (a bare point cloud: the registrar hands it to the shipped point-cloud
checkpoint, trained with PCA normals).
The figures the checks compare with are the shipped checkpoint's on these registrations
(``MEASURED``); each may rise by 25 % (at least 0.05 deg / 0.02 % of the object diagonal,
for float noise across CPUs: the policy's argmax can flip on a last bit). That is tighter than
``evaluation.regression``'s floors (0.5 deg, 0.5 %), which these sub-degree errors would sit far below:
with them, a policy without its two finest levels or an ensemble that ran one episode would pass.
"""
from __future__ import annotations

import numpy as np
import pytest

from artpose.geometry import rotation_error_deg, transform_points

MEASURED = {  # (ensemble, mesh normals given, other registrar options): (mean root rotation error deg, mean centroid translation error % diagonal)
    (1, True, ()): (0.424, 0.287),  # shipped checkpoint (mesh-normals recipe), default registrar
    (3, True, ()): (0.307, 0.224),  # ensemble=3
    (1, False, ()): (0.843, 0.594),  # no normals given: the point-cloud checkpoint reaper-pca.pt
    (1, True, (("levels", 7), ("level_budget", 2))): (0.583, 0.355),  # seven levels, at most two moves per level
    (1, True, (("levels", 7), ("level_budget", 2), ("source_embedding", "initial"))): (0.595, 0.353),  # the same, the source embedded once
    (1, True, (("levels", 4), ("level_budget", 2), ("source_embedding", "initial"), ("polish", 3))): (0.395, 0.316),  # four levels and a Gauss-Newton polish: reaper-fast's registrar
}


def _allowed(value: float, absolute: float) -> float:
    return value + max(absolute, 0.25 * value)


@pytest.fixture(scope="module")
def problems(tmp_path_factory):
    from artpose.data import make_split
    from evaluation.protocols import root_problems

    out = tmp_path_factory.mktemp("unseen")
    make_split(out, None, instances=1, views=2, seed=7)
    rows = []
    for seed in range(3):
        for _, source, target, camera_T_root, diagonal, init, normals in root_problems(out, None, source_points=8192,
                                                                                       seed=seed, with_normals=True):
            rows.append((source, target, camera_T_root, diagonal, init, normals))
    return rows


@pytest.mark.parametrize("ensemble,with_normals,options", list(MEASURED))
def test_shipped_reaper_root_accuracy_holds(problems, ensemble, with_normals, options):
    from policies.registrar import ReaperRegistrar

    registrar = ReaperRegistrar(ensemble=ensemble, **dict(options))
    rot, trans = [], []
    for source, target, truth, diagonal, init, normals in problems:
        pose = registrar.register(source, target, init, source_normals=normals if with_normals else None).target_T_source
        centre = source.mean(axis=0)[None]
        rot.append(float(rotation_error_deg(pose, truth)))
        trans.append(100 * float(np.linalg.norm(transform_points(pose, centre) - transform_points(truth, centre))) / diagonal)
    mean_rot, mean_trans = float(np.mean(rot)), float(np.mean(trans))
    print(f"ensemble {ensemble}, normals {with_normals}, options {dict(options)}: {len(rot)} registrations, mean rotation {mean_rot:.3f} deg, "
          f"translation {mean_trans:.3f} %")
    expected_rot, expected_trans = MEASURED[ensemble, with_normals, options]
    assert len(rot) >= 36
    assert mean_rot <= _allowed(expected_rot, 0.05), f"mean root rotation {mean_rot:.3f} deg, measured {expected_rot:.3f}"
    assert mean_trans <= _allowed(expected_trans, 0.02), f"mean translation {mean_trans:.3f} %, measured {expected_trans:.3f}"


def test_reaper_fast_registers_the_measured_fast_setting():
    """`reaper-fast` is the guarded entry above: its registrar options are one of MEASURED's keys, and
    its joint solve leaves out the half-turned root candidates (variants override either)."""
    from artpose.configuration import leaves
    from artpose.methods import method_config
    from artpose.registry import get_method

    fast, default = method_config("reaper-fast"), method_config("reaper+gtsam")
    changed = {k for (k, v, _), (_, d, _) in zip(leaves(fast), leaves(default)) if v != d}
    assert changed == {"registrar.levels", "registrar.level_budget", "registrar.source_embedding", "registrar.polish",
                       "children.flip_candidates"}
    registrar_options = tuple((k, getattr(fast.registrar, k)) for k in ("levels", "level_budget", "source_embedding", "polish"))
    assert (1, True, registrar_options) in MEASURED
    method = get_method("reaper-fast")
    assert method.name == "reaper-fast" and method.child_solver.flip_candidates is False
    for key, value in registrar_options:
        assert getattr(method.root_registrar, key) == value
    assert method.root_registrar.ensemble == 1
    assert get_method("reaper-fast[polish=5;flip_candidates=true]").root_registrar.polish == 5
    assert get_method("reaper-fast[flip_candidates=true]").child_solver.flip_candidates is True
