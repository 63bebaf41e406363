"""Classical root registrars (Open3D ICP, KISS-ICP, FPFH + RANSAC): recovery of a known pose on a
synthetic partial cloud, bad input, non-convergence, determinism, caching and composition."""
from __future__ import annotations

import numpy as np
import pytest

from artpose.errors import ConfigError, RegistrationError
from artpose.geometry import make_pose, perturb_pose, rotation_error_deg, transform_points
from artpose.mdp import demo_pair
from artpose.model import Mesh
from artpose.registration import GlobalThenLocal, Registrar
from baselines.fpfh import FPFHRansac
from baselines.icp import IcpStage, Open3DICP
from baselines.kiss import KissICPRegistrar


@pytest.fixture(scope="module")
def pair():
    """An asymmetric 0.8 m block seen from one side, 2 mm sensor noise, 1024 model / 512 observed points."""
    return demo_pair(seed=2, num_source=1024, num_target=512)


def _box(size, centre):
    sx, sy, sz = np.asarray(size) / 2
    corners = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)]) + centre
    faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                      [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return Mesh(corners, faces)


@pytest.fixture(scope="module")
def asymmetric_pair():
    """A clearly asymmetric shape (slab, tall post at one corner, arm along one edge) for global
    registration: (source, target, true target_T_source, diagonal). The target is a separate,
    denser sampling of the half facing the camera, with 1 mm noise."""
    rng = np.random.default_rng(5)
    mesh = Mesh.concatenate([_box((0.6, 0.4, 0.08), (0.0, 0.0, 0.0)), _box((0.08, 0.08, 0.5), (0.26, 0.16, 0.29)),
                             _box((0.35, 0.06, 0.12), (-0.1, -0.17, 0.1))])
    source = mesh.sample(1500, rng)
    dense = mesh.sample(6000, rng)
    truth = make_pose(perturb_pose(np.eye(4), rng, np.pi, 0.0)[:3, :3], np.array([0.1, -0.05, 1.6]))
    view = transform_points(truth, dense)
    centre = view.mean(axis=0)
    toward_camera = -centre / np.linalg.norm(centre)
    target = view[(view - centre) @ toward_camera > -0.05][:800]
    target = target + rng.normal(scale=0.001, size=target.shape)
    return source, target, truth, float(np.linalg.norm(mesh.vertices.max(0) - mesh.vertices.min(0)))


def _init(pair, seed, angle_deg=30.0, frac=0.05):
    return perturb_pose(pair.true_target_T_source, np.random.default_rng(seed), np.radians(angle_deg), frac * pair.diagonal)


def _errors(pose, truth, source, diagonal):
    centre = source.mean(axis=0)[None]
    shift = np.linalg.norm(transform_points(pose, centre) - transform_points(truth, centre))
    return float(rotation_error_deg(pose, truth)), float(shift / diagonal)


LOCAL = {
    "icp": lambda: Open3DICP(),
    "icp-huber": lambda: Open3DICP(robust_kernel="huber"),
    "icp-plain": lambda: Open3DICP(robust_kernel=None),
    "icp-p2p": lambda: Open3DICP("point-to-point"),
    "kiss-icp": lambda: KissICPRegistrar(),
}
# point-to-point ICP and KISS-ICP end farther from the truth on this pair than point-to-plane ICP
TOLERANCE_DEG = {"icp": 1.5, "icp-huber": 1.5, "icp-plain": 1.5, "icp-p2p": 6.0, "kiss-icp": 6.0}


@pytest.mark.parametrize("name", sorted(LOCAL))
@pytest.mark.parametrize("seed", [0, 1])
def test_local_registrars_recover_a_perturbation_of_a_partial_cloud(pair, name, seed):
    registrar = LOCAL[name]()
    init = _init(pair, seed)
    init_rot, _ = _errors(init, pair.true_target_T_source, pair.source, pair.diagonal)
    assert init_rot > 5.0
    result = registrar.register(pair.source, pair.target, init)
    rot, shift = _errors(result.target_T_source, pair.true_target_T_source, pair.source, pair.diagonal)
    assert rot < TOLERANCE_DEG[name] and rot < init_rot / 3
    assert shift < 0.03
    assert isinstance(registrar, Registrar) and registrar.needs_init
    assert result.iterations > 0 and result.time_s > 0
    assert 0 < result.chamfer_m < 0.03 * pair.diagonal and result.fitness > 0.8
    # the trajectory starts at the init and ends at the answer
    np.testing.assert_allclose(result.trajectory[0], init, atol=1e-9)
    np.testing.assert_allclose(result.trajectory[-1], result.target_T_source, atol=1e-12)


def test_icp_converges_and_says_so_from_a_small_error(pair):
    result = Open3DICP().register(pair.source, pair.target, _init(pair, 3, angle_deg=5.0, frac=0.01))
    assert result.converged and result.message == ""
    # every stage stops once an iteration moves the pose less than the tolerance: fewer than the budget
    assert 0 < result.iterations < sum(s.max_iterations for s in Open3DICP().stages)
    assert result.extras["restarts"] == 0  # a converged run is not started again


@pytest.mark.parametrize("registrar", [Open3DICP(max_iterations=1), Open3DICP("point-to-point", max_iterations=1),
                                       KissICPRegistrar(max_iterations=1)], ids=["icp", "icp-p2p", "kiss-icp"])
def test_one_iteration_from_far_is_reported_not_converged(pair, registrar):
    init = _init(pair, 4)
    result = registrar.register(pair.source, pair.target, init)
    assert not result.converged and result.message
    assert result.iterations == 1
    assert not np.allclose(result.target_T_source, np.eye(4))


@pytest.mark.parametrize("registrar", [Open3DICP(), KissICPRegistrar()], ids=["icp", "kiss-icp"])
def test_init_out_of_reach_reports_no_correspondences(pair, registrar):
    far = pair.true_target_T_source.copy()
    far[:3, 3] += 10 * pair.diagonal
    result = registrar.register(pair.source, pair.target, far)
    assert not result.converged and "no correspondences" in result.message
    assert result.iterations == 0
    np.testing.assert_allclose(result.target_T_source, far, atol=1e-9)  # the init, never an identity


REGISTRARS = [Open3DICP(), Open3DICP("point-to-point"), KissICPRegistrar(), FPFHRansac()]
IDS = ["icp", "icp-p2p", "kiss-icp", "fpfh"]


@pytest.mark.parametrize("registrar", REGISTRARS, ids=IDS)
@pytest.mark.parametrize("bad, what", [
    (np.zeros((0, 3)), "at least"),
    (np.full((50, 3), np.nan), "finite"),
    (np.zeros((50, 2)), "(N, 3)"),
    (np.random.default_rng(0).normal(size=(2, 3)), "at least"),
])
def test_bad_clouds_raise(pair, registrar, bad, what):
    init = pair.true_target_T_source
    with pytest.raises(RegistrationError, match=what.replace("(", r"\(").replace(")", r"\)")):
        registrar.register(pair.source, bad, init)
    with pytest.raises(RegistrationError):
        registrar.register(bad, pair.target, init)


@pytest.mark.parametrize("registrar", REGISTRARS, ids=IDS)
def test_non_rigid_init_raises(pair, registrar):
    sheared = pair.true_target_T_source.copy()
    sheared[:3, :3] *= 1.5
    with pytest.raises(RegistrationError, match="rigid"):
        registrar.register(pair.source, pair.target, sheared)


@pytest.mark.parametrize("registrar", [Open3DICP(), KissICPRegistrar()], ids=["icp", "kiss-icp"])
def test_local_methods_need_an_init(pair, registrar):
    with pytest.raises(RegistrationError, match="init"):
        registrar.register(pair.source, pair.target, None)


def test_fpfh_needs_enough_points_after_downsampling(pair):
    with pytest.raises(RegistrationError, match="down-sampling"):
        FPFHRansac(voxel=0.5).register(pair.source, pair.target)


@pytest.mark.parametrize("make", [lambda: Open3DICP(variant="plane"), lambda: Open3DICP(robust_kernel="cauchy"),
                                  lambda: Open3DICP(stages=[IcpStage(-1.0, 5)]), lambda: Open3DICP(max_iterations=0),
                                  lambda: KissICPRegistrar(stages=[]), lambda: FPFHRansac(voxel=0.0),
                                  lambda: Open3DICP(scale=-1.0).register(np.random.default_rng(0).normal(size=(20, 3)),
                                                                         np.random.default_rng(1).normal(size=(20, 3)),
                                                                         np.eye(4))])
def test_bad_options_raise(make):
    with pytest.raises((ConfigError, RegistrationError)):
        make()


def test_fpfh_then_icp_finds_an_asymmetric_shape_from_scratch(asymmetric_pair):
    source, target, truth, diagonal = asymmetric_pair
    registrar = GlobalThenLocal(FPFHRansac(seed=0), Open3DICP())
    assert not registrar.needs_init
    result = registrar.register(source, target)
    rot, shift = _errors(result.target_T_source, truth, source, diagonal)
    assert rot < 2.0 and shift < 0.02
    assert result.converged
    # the global pose heads the trajectory, then the local one's
    assert len(result.trajectory) >= 2


def test_fpfh_same_seed_same_pose(asymmetric_pair):
    source, target, _, _ = asymmetric_pair
    a = FPFHRansac(seed=7).register(source, target)
    b = FPFHRansac(seed=7).register(source, target)
    np.testing.assert_array_equal(a.target_T_source, b.target_T_source)
    assert a.iterations == 0 and a.extras["ransac_max_iterations"] > 0


@pytest.mark.parametrize("make", [Open3DICP, KissICPRegistrar], ids=["icp", "kiss-icp"])
def test_local_registrars_are_deterministic_and_cache_the_source(pair, make):
    registrar = make()
    init = _init(pair, 5)
    a = registrar.register(pair.source, pair.target, init)
    b = registrar.register(pair.source, pair.target, init)
    # deterministic up to the last bit of Eigen's vectorised sums (alignment-dependent)
    np.testing.assert_allclose(a.target_T_source, b.target_T_source, rtol=0, atol=1e-12)
    assert a.iterations == b.iterations and a.converged == b.converged
    assert len(registrar._cache) == 1
    # an edited copy is a new source, never served from the cache
    moved = pair.source + np.array([0.01, 0.0, 0.0])
    registrar.register(moved, pair.target, init)
    assert len(registrar._cache) == 2


def test_scale_follows_the_object_size(pair):
    """The same problem shrunk to 15 % (eyeglasses-sized): thresholds follow the source diagonal."""
    k = 0.15
    shrink = np.diag([k, k, k, 1.0])
    truth = shrink @ pair.true_target_T_source @ np.linalg.inv(shrink)
    init = perturb_pose(truth, np.random.default_rng(0), np.radians(30), 0.05 * k * pair.diagonal)
    for registrar in (Open3DICP(), KissICPRegistrar()):
        result = registrar.register(pair.source * k, pair.target * k, init)
        rot, shift = _errors(result.target_T_source, truth, pair.source * k, k * pair.diagonal)
        assert rot < 6.0 and shift < 0.03, registrar.name
        assert result.extras["scale_m"] == pytest.approx(k * np.linalg.norm(pair.source.max(0) - pair.source.min(0)))


def test_icp_returns_the_better_earlier_pose_when_a_later_stage_diverges(pair, monkeypatch):
    registrar = Open3DICP(restart_deg=None)
    init = _init(pair, 6)
    honest = registrar.register(pair.source, pair.target, init)
    assert "diverged" not in honest.message
    # pretend the last stage's pose fits 1.5x worse than the pose after the first stage
    fake = iter([1.0, 1.2, 1.5])
    monkeypatch.setattr(Open3DICP, "_chamfer", staticmethod(lambda tree, target, pose: next(fake)))
    result = registrar.register(pair.source, pair.target, init)
    assert not result.converged and "diverged" in result.message
    np.testing.assert_allclose(result.target_T_source, result.trajectory[1], atol=1e-12)
    assert not np.allclose(result.target_T_source, result.trajectory[-1])
    with pytest.raises(ConfigError):
        Open3DICP(divergence_ratio=0.5)


def test_icp_does_not_call_an_exact_fit_diverged():
    """Noise-free point-to-point ICP lands on the exact pose: the stages' chamfers are rounding noise
    (~1e-16 m), whose ratios mean nothing, so the run is converged, not "diverged"."""
    rng = np.random.default_rng(0)
    truth = make_pose(perturb_pose(np.eye(4), np.random.default_rng(3), np.radians(30), 0.0)[:3, :3],
                      np.array([0.05, -0.02, 1.0]))
    source = rng.uniform(-0.2, 0.2, (2000, 3))
    target = transform_points(truth, source[:500])
    init = perturb_pose(truth, np.random.default_rng(1), np.radians(5), 0.01)
    result = Open3DICP("point-to-point").register(source, target, init)
    assert result.chamfer_m < 1e-9
    assert result.converged and "diverged" not in result.message, result.message
    np.testing.assert_allclose(result.target_T_source, truth, atol=1e-9)


def test_icp_starts_again_when_a_run_does_not_settle_and_keeps_the_best_fit(pair):
    """Stages too short to settle from 30 degrees: six restarts from the pose turned +-restart_deg,
    the best chamfer kept (never worse than the first run's); a settled run is not restarted."""
    stages = (IcpStage(0.2, 2), IcpStage(0.05, 2, 0.01))
    init = _init(pair, 1)
    once = Open3DICP(stages=stages, restart_deg=None).register(pair.source, pair.target, init)
    again = Open3DICP(stages=stages, restart_deg=15.0).register(pair.source, pair.target, init)
    assert not once.converged and once.extras["restarts"] == 0
    assert again.extras["restarts"] == 6 and again.iterations > once.iterations
    assert again.chamfer_m <= once.chamfer_m + 1e-12
    np.testing.assert_allclose(again.trajectory[0], init, atol=1e-12)
    np.testing.assert_allclose(again.trajectory[-1], again.target_T_source, atol=1e-12)
    settled = Open3DICP().register(pair.source, pair.target, pair.true_target_T_source)
    assert settled.converged and settled.extras["restarts"] == 0


def test_source_to_target_direction_registers_but_less_well(pair):
    """Full model onto the partial view (kept for comparison): unseen model faces find false
    counterparts, so it ends farther from the truth than the default direction."""
    init = _init(pair, 0, 15.0, 0.02)
    errors = {}
    for direction in ("source-to-target", "target-to-source"):
        result = Open3DICP(direction=direction).register(pair.source, pair.target, init)
        errors[direction] = _errors(result.target_T_source, pair.true_target_T_source, pair.source, pair.diagonal)[0]
    init_rot = _errors(init, pair.true_target_T_source, pair.source, pair.diagonal)[0]
    assert errors["source-to-target"] < init_rot
    assert errors["target-to-source"] < errors["source-to-target"]


def test_root_registration_benchmark_runs_on_a_tiny_split(tmp_path, monkeypatch):
    """benchmarks/bench_registration.run on a one-instance split: rows, summary and the markdown."""
    import importlib.util
    import sys
    from pathlib import Path

    from artpose.data import make_split

    spec = importlib.util.spec_from_file_location(
        "bench_registration", Path(__file__).resolve().parents[1] / "benchmarks" / "bench_registration.py")
    bench = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "bench_registration", bench)  # dataclasses look their module up there
    spec.loader.exec_module(bench)
    make_split(tmp_path, categories=["oven"], instances=1, views=1, max_points=512)
    report = bench.run(tmp_path, {"icp": lambda s: Open3DICP(scale=s)}, trials=2, source_points=1024)
    rows = report["rows"]
    assert report["settings"]["problems"] == 1 and len(rows) == 2
    assert [r["cold"] for r in rows] == [True, False]
    stats = report["summary"]["icp"]["all"]
    assert stats["n"] == 2 and 0 <= stats["success_rate"] <= 1
    assert stats["mean_rotation_deg"] < 10.0  # an oven body from a 30 degree init
    assert "| icp |" in bench.format_markdown(report)


def test_free_space_fraction_counts_model_points_in_front_of_the_observed_surface():
    """A wall at 1 m seen by the camera at the origin: a copy of it 0.3 m nearer lies in seen-through
    space (fraction 1), the wall itself and a copy behind it do not (0), a copy off to the side
    lies on no observed ray (0)."""
    from baselines.fpfh import free_space_fraction

    grid = np.stack(np.meshgrid(np.linspace(-0.2, 0.2, 21), np.linspace(-0.2, 0.2, 21)), -1).reshape(-1, 2)
    wall = np.column_stack([grid, np.ones(len(grid))])
    def at(depth, shift=0.0):
        return np.column_stack([(grid + shift) * depth, np.full(len(grid), depth)])
    assert free_space_fraction(at(0.7), wall, np.eye(4), 0.02) == pytest.approx(1.0)
    assert free_space_fraction(wall, wall, np.eye(4), 0.02) == 0.0
    assert free_space_fraction(at(1.3), wall, np.eye(4), 0.02) == 0.0
    assert free_space_fraction(at(0.7, shift=2.0), wall, np.eye(4), 0.02) == 0.0
    half = np.vstack([at(0.7)[: len(grid) // 2], wall[len(grid) // 2:]])
    assert free_space_fraction(half, wall, np.eye(4), 0.02) == pytest.approx((len(grid) // 2) / len(grid))


def test_free_space_fraction_ignores_repeated_target_points():
    """Each observed point given twice: the ray spacing is measured between distinct rays, so the
    answer is the same as with each point once (a zero spacing would switch the test off)."""
    from baselines.fpfh import free_space_fraction

    grid = np.stack(np.meshgrid(np.linspace(-0.2, 0.2, 21), np.linspace(-0.2, 0.2, 21)), -1).reshape(-1, 2)
    wall = np.column_stack([grid, np.ones(len(grid))])
    nearer = np.column_stack([grid * 0.7, np.full(len(grid), 0.7)])
    twice = np.repeat(wall, 2, axis=0)
    assert free_space_fraction(nearer, twice, np.eye(4), 0.02) == pytest.approx(1.0)
    some = nearer[::3]
    assert free_space_fraction(some, twice, np.eye(4), 0.02) == free_space_fraction(some, wall, np.eye(4), 0.02)
    assert free_space_fraction(nearer, np.repeat(wall[:1], 50, axis=0), np.eye(4), 0.02) == 0.0  # one ray: no spacing


def test_principal_flips_turn_half_round_about_the_centroid(asymmetric_pair):
    from baselines.fpfh import principal_flips

    source, _, truth, _ = asymmetric_pair
    poses = principal_flips(truth, source)
    assert len(poses) == 4 and poses[0] is truth
    centre = source.mean(axis=0)[None]
    for pose in poses[1:]:
        assert rotation_error_deg(pose, truth) == pytest.approx(180.0, abs=1e-6)
        np.testing.assert_allclose(transform_points(pose, centre), transform_points(truth, centre), atol=1e-9)


def test_fpfh_hypotheses_find_an_asymmetric_shape_and_keep_the_best_score(asymmetric_pair):
    from baselines.fpfh import FPFHHypotheses

    source, target, truth, diagonal = asymmetric_pair
    registrar = FPFHHypotheses(seed=0, runs=2)
    assert not registrar.needs_init and isinstance(registrar, Registrar)
    result = registrar.register(source, target)
    rot, shift = _errors(result.target_T_source, truth, source, diagonal)
    assert rot < 2.0 and shift < 0.02
    scores = [c["score"] for c in result.extras["candidates"]]
    assert len(scores) == 2 * 4 and result.extras["chosen"] == int(np.argmin(scores))
    assert result.iterations > 0 and result.time_s > 0
    # the same seed gives the same pose
    again = FPFHHypotheses(seed=0, runs=2).register(source, target)
    np.testing.assert_allclose(again.target_T_source, result.target_T_source, atol=1e-9)
    with pytest.raises(ConfigError):
        FPFHHypotheses(runs=0)


def test_fpfh_hypotheses_pass_source_normals_to_a_refiner_that_takes_them(asymmetric_pair):
    from baselines.fpfh import FPFHHypotheses

    class Refiner:  # ICP that records the normals it was given
        needs_init, uses_source_normals, name = True, True, "recording-icp"

        def __init__(self):
            self.icp, self.given = Open3DICP(), []

        def register(self, source, target, init=None, source_normals=None):
            self.given.append(source_normals)
            return self.icp.register(source, target, init)

    source, target, _, _ = asymmetric_pair
    normals = np.tile([0.0, 0.0, 1.0], (len(source), 1))
    refiner = Refiner()
    registrar = FPFHHypotheses(seed=0, runs=1, refiner=refiner)
    assert registrar.uses_source_normals and not FPFHHypotheses(runs=1).uses_source_normals
    registrar.register(source, target, source_normals=normals)
    assert len(refiner.given) == 4 and all(n is normals for n in refiner.given)  # one per flipped start


def test_icp_root_accuracy_on_a_small_generated_split(tmp_path, monkeypatch):
    """Regression guard of point-to-plane ICP on real rendered views (4 categories, 8 views, 3 inits
    of up to 30 deg / 5 % each). The bounds sit about a quarter above what the default stages
    give; without their finest stage (0.05 / 0.01 kernel) the mean, the median and the converged
    count fail them."""
    import importlib.util
    import sys
    from pathlib import Path

    from artpose.data import make_split

    spec = importlib.util.spec_from_file_location(
        "bench_registration", Path(__file__).resolve().parents[1] / "benchmarks" / "bench_registration.py")
    bench = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "bench_registration", bench)
    spec.loader.exec_module(bench)
    make_split(tmp_path, categories=["laptop", "drawer", "eyeglasses", "dishwasher"], instances=1, views=2, max_points=1024)
    report = bench.run(tmp_path, {"icp": lambda s: Open3DICP(scale=s)}, trials=3)
    stats = report["summary"]["icp"]["all"]
    worst_rot = max(r["rotation_deg"] for r in report["rows"])
    worst_trans = 100 * max(r["translation_frac"] for r in report["rows"])
    print(f"icp: mean {stats['mean_rotation_deg']:.3f} deg, median {stats['median_rotation_deg']:.3f}, "
          f"p90 {stats['p90_rotation_deg']:.2f}, worst {worst_rot:.2f} deg / {worst_trans:.2f} %, "
          f"mean trans {stats['mean_translation_pct']:.2f} %, converged {stats['converged_rate']:.2f}")
    assert stats["n"] == 24
    assert stats["mean_rotation_deg"] < 0.9 and stats["median_rotation_deg"] < 0.18
    assert stats["p90_rotation_deg"] < 3.7 and worst_rot < 5.5
    assert stats["mean_translation_pct"] < 0.88 and worst_trans < 3.4
    assert stats["success_rate"] >= 0.95 and stats["converged_rate"] >= 0.9


def test_fpfh_ransac_runs_on_one_open3d_thread_and_restores_the_setting(pair, monkeypatch):
    """More RANSAC threads give load-dependent poses (Open3D shares iterations out dynamically)."""
    import open3d as o3d

    from baselines import fpfh

    seen = []
    real = fpfh._reg.registration_ransac_based_on_feature_matching

    def spy(*args, **kwargs):
        seen.append(o3d.utility.get_max_threads())
        return real(*args, **kwargs)

    monkeypatch.setattr(fpfh._reg, "registration_ransac_based_on_feature_matching", spy)
    before = o3d.utility.get_max_threads()
    first = FPFHRansac(seed=3).register(pair.source, pair.target)
    again = FPFHRansac(seed=3).register(pair.source, pair.target)
    assert seen == [1, 1] and o3d.utility.get_max_threads() == before
    assert np.array_equal(first.target_T_source, again.target_T_source)
