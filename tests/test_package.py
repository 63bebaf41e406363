"""The package as shipped: declared dependencies, the licence, the version, the command line's
entry points and choices, the gymnasium registration, the CLI's progress bars."""
from __future__ import annotations

import ast
import io
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from typer.testing import CliRunner

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
FIRST_PARTY = {"artpose", "baselines", "policies", "evaluation"}
# import name -> the requirements (distribution[extra]) that provide it, where the names differ
PROVIDERS = {
    "open3d": {"open3d-cpu", "open3d"},
    "yaml": {"pyyaml"},
    "PIL": {"pillow"},
    "sklearn": {"scikit-learn"},
    "kiss_icp": {"kiss-icp"},
    "mapbox_earcut": {"mapbox-earcut"},
    "collada": {"pycollada"},
    "distributed": {"dask[distributed]", "distributed"},
    "pytest_benchmark": {"pytest-benchmark"},
}


def _env() -> dict[str, str]:
    """This checkout first on the path of a child interpreter."""
    return {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(args, cwd=REPO, env=_env(), capture_output=True, text=True, timeout=120)


# ---------------------------------------------------------------- dependencies
def _keys(requirements) -> set[str]:
    """``name`` and ``name[extra]`` of each requirement, names canonical."""
    out = set()
    for text in requirements:
        req = Requirement(text)
        name = canonicalize_name(req.name)
        out |= {name} | {f"{name}[{extra}]" for extra in req.extras}
    return out


def _imported(folders, with_importorskip: bool = False) -> dict[str, set[str]]:
    """Top-level module name -> files importing it (absolute imports anywhere in the file; with
    ``with_importorskip`` also ``pytest.importorskip("name")``)."""
    found: dict[str, set[str]] = {}
    for folder in folders:
        for path in sorted((REPO / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    names = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                elif (with_importorskip and isinstance(node, ast.Call) and getattr(node.func, "attr", "") == "importorskip"
                      and node.args and isinstance(node.args[0], ast.Constant)):
                    names = [node.args[0].value]
                else:
                    continue
                for name in names:
                    found.setdefault(name.split(".")[0], set()).add(str(path.relative_to(REPO)))
    return found


def _undeclared(imported: dict[str, set[str]], declared: set[str], local: set[str]) -> dict[str, set[str]]:
    return {name: files for name, files in imported.items()
            if name not in sys.stdlib_module_names and name not in local
            and not (PROVIDERS.get(name, {canonicalize_name(name)}) & declared)}


def test_every_third_party_module_the_packages_import_is_declared():
    extras = PYPROJECT["project"]["optional-dependencies"]
    declared = _keys(PYPROJECT["project"]["dependencies"]) | _keys(r for reqs in extras.values() for r in reqs)
    imported = _imported(sorted(FIRST_PARTY))
    assert {"numpy", "torch", "trimesh", "collada", "distributed"} <= set(imported)  # the walk sees them
    assert _undeclared(imported, declared, FIRST_PARTY) == {}


def test_optional_modules_sit_in_their_named_extras_and_trimesh_needs_are_core():
    extras = {name: _keys(reqs) for name, reqs in PYPROJECT["project"]["optional-dependencies"].items()}
    core = _keys(PYPROJECT["project"]["dependencies"])
    assert "pycollada" in extras["collada"] and "pycollada" not in core
    assert "dask[distributed]" in extras["dask"] and "dask" not in core
    assert {"networkx", "mapbox-earcut", "trimesh"} <= core


def test_the_test_extra_holds_everything_the_tests_and_benchmarks_import():
    test_extra = _keys(PYPROJECT["project"]["optional-dependencies"]["test"])
    declared = _keys(PYPROJECT["project"]["dependencies"]) | test_extra
    local = FIRST_PARTY | {p.stem for p in (REPO / "tests").glob("*.py")} | {p.stem for p in (REPO / "benchmarks").glob("*.py")}
    imported = _imported(["tests", "benchmarks"], with_importorskip=True)
    assert {"pytest", "hypothesis", "yourdfpy", "collada", "distributed"} <= set(imported)
    assert _undeclared(imported, declared, local) == {}
    for name, reqs in PYPROJECT["project"]["optional-dependencies"].items():  # every optional feature is tested
        assert _keys(reqs) <= test_extra, name


def test_a_missing_pycollada_names_the_extra(tmp_path, monkeypatch):
    from artpose.errors import ModelError
    from artpose.urdf import read_mesh

    import trimesh  # noqa: F401  (imported before collada is hidden: its COLLADA reader keeps pycollada)
    path = tmp_path / "m.dae"
    path.write_text("<COLLADA/>")
    monkeypatch.setitem(sys.modules, "collada", None)  # import collada -> ImportError
    with pytest.raises(ModelError, match=re.escape('needs pycollada: pip install "artpose[collada]"')):
        read_mesh(path)


# ---------------------------------------------------------------- licence and version
def test_the_licence_file_is_the_declared_mit_licence():
    assert PYPROJECT["project"]["license"] == "MIT"
    text = (REPO / "LICENSE").read_text()
    assert text.startswith("MIT License\n") and "Copyright (c) 2026 the artpose developers" in text
    assert "Permission is hereby granted, free of charge, to any person obtaining a copy" in text
    assert 'THE SOFTWARE IS PROVIDED "AS IS", WITHOUT WARRANTY OF ANY KIND' in text


def test_the_version_has_one_source_that_setuptools_reads_without_importing_artpose():
    import artpose

    assert re.fullmatch(r"\d+\.\d+\.\d+", artpose.__version__)
    project = PYPROJECT["project"]
    assert "version" not in project and "version" in project["dynamic"]
    assert PYPROJECT["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "artpose.__version__"}
    code = ("import sys; from setuptools.config.pyprojecttoml import read_configuration; "
            "v = read_configuration('pyproject.toml')['project']['version']; "
            "print(v, sorted(m for m in ('artpose', 'numpy', 'gymnasium') if m in sys.modules))")
    result = _run(sys.executable, "-c", code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == [artpose.__version__, "[]"]


def test_version_option_and_python_m_artpose_print_the_version():
    import artpose

    expected = f"artpose {artpose.__version__}"
    for args in ([sys.executable, "-m", "artpose", "--version"],
                 [sys.executable, "-c", "from artpose.cli import main; main()", "--version"]):
        result = _run(*args)
        assert result.returncode == 0 and result.stdout.strip() == expected, (args, result.stderr)
    result = _run(sys.executable, "-m", "artpose", "methods")  # a command through python -m
    assert result.returncode == 0 and "icp+gtsam" in result.stdout, result.stderr
    script = Path(sys.executable).with_name("artpose")
    if script.exists():
        result = _run(str(script), "--version")
        assert result.returncode == 0 and result.stdout.strip() == expected, result.stderr


# ---------------------------------------------------------------- choice-typed options
@pytest.mark.parametrize("args, valid", [
    (["evaluate", "DIR", "--methods", "icp", "--protocol", "refine,bogus"], ["refine", "global", "both"]),
    (["evaluate", "DIR", "--methods", "icp", "--backend", "threads"], ["process", "serial", "dask"]),
    (["evaluate", "DIR", "--methods", "icp", "--split", "all"], ["train", "val", "test"]),
    (["benchmark", "--protocol", "local"], ["refine", "global", "both"]),
    (["benchmark", "--preset", "huge"], ["default", "full"]),
    (["data", "show", "DIR", "--split", "testing"], ["train", "val", "test", "all"]),
])
def test_a_bad_choice_is_refused_by_the_parser_with_the_valid_ones(args, valid, tmp_path, monkeypatch):
    from artpose.cli import app

    monkeypatch.chdir(tmp_path)  # nothing may be written, wherever it would go
    result = CliRunner().invoke(app, args, terminal_width=200)
    assert result.exit_code == 2, result.output
    assert "Invalid value" in result.output and all(f"'{v}'" in result.output for v in valid), result.output
    assert list(tmp_path.iterdir()) == []


def test_the_choices_are_the_librarys_names():
    from artpose import cli
    from artpose.data import SPLITS
    from evaluation.benchmark import PRESETS
    from evaluation.evaluator import BACKENDS
    from evaluation.protocols import PROTOCOL_GROUPS, PROTOCOLS

    values = lambda enum: tuple(member.value for member in enum)  # noqa: E731
    assert values(cli.Protocol) == (*PROTOCOLS, *PROTOCOL_GROUPS)
    assert values(cli.Backend) == BACKENDS
    assert values(cli.Split) == SPLITS and values(cli.SplitOrAll) == (*SPLITS, "all")
    assert values(cli.Preset) == tuple(PRESETS)


def test_an_unknown_training_preset_is_refused_with_the_list():
    from artpose.cli import app
    from artpose.errors import ConfigError
    from policies.config import PRESETS

    result = CliRunner().invoke(app, ["train", "--config", "huge", "--out", "unused"])
    assert isinstance(result.exception, ConfigError) and str(sorted(PRESETS)) in str(result.exception)


# ---------------------------------------------------------------- gymnasium
GYM_MAKE = """
import sys
{imports}
assert "artpose.mdp" not in sys.modules
env = gymnasium.make("artpose/Registration-v0", num_points=32, max_steps=5)
obs, info = env.reset(seed=0)
obs, reward, terminated, truncated, info = env.step(0)
print(type(env.unwrapped).__name__, float(reward) in (0.5, -0.5))
"""


@pytest.mark.parametrize("imports", [
    "import artpose\nassert 'gymnasium' not in sys.modules and 'numpy' not in sys.modules\nimport gymnasium",
    "import gymnasium\nimport artpose",
    "import importlib.util, artpose\nassert importlib.util.find_spec('gymnasium')  # a probe loads nothing\nimport gymnasium",
])
def test_gymnasium_makes_the_environment_after_import_artpose(imports):
    result = _run(sys.executable, "-c", GYM_MAKE.format(imports=imports))
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["RegistrationEnv", "True"]


def test_the_registered_id_is_the_environments():
    import gymnasium

    import artpose  # noqa: F401
    from artpose import _gym_register, mdp

    assert _gym_register.ENV_ID == mdp.ENV_ID
    assert gymnasium.spec(mdp.ENV_ID).entry_point == "artpose.mdp:RegistrationEnv"


# ---------------------------------------------------------------- the CLI's progress bars
def test_a_progress_bar_is_made_on_its_first_update_and_closed_on_leaving():
    from artpose.cli import _progress

    out = io.StringIO()
    with _progress("things", "case", file=out, mininterval=0) as bar:
        bar.step("before any total")  # no bar yet: nothing happens
        assert bar.bar is None and out.getvalue() == ""
        bar(1, 3)
        bar.step("a b")
        assert (bar.bar.n, bar.bar.total) == (2, 3) and "things" in out.getvalue()
    assert "a b" in out.getvalue() and "case" in out.getvalue()
    assert bar.bar.disable  # tqdm marks a closed bar disabled


def test_a_progress_bar_below_its_minimum_total_is_never_made_and_an_error_still_closes_it():
    from artpose.cli import _progress

    out = io.StringIO()
    with _progress("one", "obs", min_total=2, file=out) as bar:
        bar(1, 1)
    assert bar.bar is None and out.getvalue() == ""
    with pytest.raises(RuntimeError), _progress("two", file=out) as bar:
        bar(1, 4)
        raise RuntimeError("refused")
    assert bar.bar.disable
