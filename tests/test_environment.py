"""The install must stay CPU-only: a CUDA build of torch is several GB and useless here."""
from __future__ import annotations

import importlib.metadata as md

import torch


def test_torch_is_cpu_build():
    assert torch.version.cuda is None, f"CUDA torch build installed ({torch.__version__})"
    nvidia = [d.metadata["Name"] for d in md.distributions() if (d.metadata["Name"] or "").lower().startswith("nvidia-")]
    assert not nvidia, f"CUDA runtime packages installed: {nvidia}"


def test_cli_help_lists_commands():
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", "artpose.cli", "--help"], capture_output=True, text=True, check=True)
    assert "methods" in out.stdout and "data" in out.stdout


def _check_env():
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[1] / "scripts" / "check_env.py"
    spec = importlib.util.spec_from_file_location("check_env", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_setup_check_accepts_this_environment_and_the_lock_pins_every_requirement():
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name
    check_env = _check_env()
    assert check_env.main() == 0
    lock = check_env.locked()
    wanted = [Requirement(t) for t in md.requires("artpose")]
    wanted = [r for r in wanted if r.marker is None or r.marker.evaluate({"extra": "test"})]
    assert wanted and all(canonicalize_name(r.name) in lock for r in wanted), sorted(set(r.name for r in wanted) - set(lock))
    assert str(lock["torch"].specifier) == "==2.13.0"


def test_setup_check_names_what_is_missing_or_off_the_lock():
    check_env = _check_env()
    have = check_env.installed()
    assert check_env.missing(have) == []
    numpy = dict(have, numpy="1.0.0")
    assert any(g.startswith("numpy 1.0.0") for g in check_env.missing(numpy))
    scipy_gone = {k: v for k, v in have.items() if k != "scipy"}
    assert check_env.missing(scipy_gone) == ["scipy (not installed)"]
    assert check_env.missing({}) == ["artpose"]


def test_setup_check_refuses_cuda_torch_and_the_full_open3d(monkeypatch):
    import platform
    check_env = _check_env()
    have = check_env.installed()
    monkeypatch.setattr(check_env, "installed", lambda: dict(have, torch="2.13.0+cu128"))
    assert check_env.main() == 1
    monkeypatch.setattr(check_env, "installed", lambda: dict(have, **{"nvidia-cublas-cu12": "12.8"}))
    assert check_env.main() == 1
    if platform.system() == "Linux" and platform.machine() == "x86_64":
        monkeypatch.setattr(check_env, "installed", lambda: dict(have, open3d="0.20.0"))
        assert check_env.main() == 1


def _venv_home(tmp_path, free_mb: dict, need_mb: int, candidates: list):
    """Run scripts/venv_home.sh under a fake df that reports free_mb[top-level folder of tmp_path]."""
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path
    script = Path(__file__).resolve().parents[1] / "scripts" / "venv_home.sh"
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    fake_df = bin_dir / "df"
    fake_df.write_text(
        f"#!{sys.executable}\n"
        "import json, os, sys\n"
        f"root, table = {str(tmp_path)!r}, json.loads({json.dumps(json.dumps(free_mb))})\n"
        "mount = os.path.relpath(os.path.realpath(sys.argv[-1]), root).split(os.sep)[0]\n"
        "free = table[mount] if '-Pm' in sys.argv else table[mount] * 1024\n"
        "print('Filesystem 1-blocks Used Available Capacity Mounted on')\n"
        "print(f'fake{mount} 999999 0 {free} 0% /{mount}')\n")
    fake_df.chmod(0o755)
    for name in free_mb:
        (tmp_path / name).mkdir()
    env = dict(os.environ, PATH=f"{bin_dir}:{os.environ['PATH']}",
               ARTPOSE_VENV_DIRS=" ".join(str(tmp_path / c) for c in candidates))
    return subprocess.run(["bash", str(script), str(need_mb)], cwd=tmp_path / "repo", env=env,
                          capture_output=True, text=True)


def test_setup_puts_the_venv_in_the_checkout_when_its_disk_has_room(tmp_path):
    out = _venv_home(tmp_path, {"repo": 5000, "shm": 20000}, 2400, ["shm"])
    assert (out.returncode, out.stdout.strip()) == (0, ".")


def test_setup_puts_the_venv_on_another_disk_when_the_checkout_is_full(tmp_path):
    out = _venv_home(tmp_path, {"repo": 287, "full": 100, "shm": 20000}, 2400, ["missing", "full", "shm"])
    assert (out.returncode, out.stdout.strip()) == (0, str(tmp_path / "shm")), out.stderr


def test_setup_says_what_is_free_where_when_no_disk_has_room(tmp_path):
    out = _venv_home(tmp_path, {"repo": 287, "shm": 64}, 2400, ["shm"])
    assert out.returncode == 1 and out.stdout == ""
    assert "needs about 2400 MB" in out.stderr and "287 MB on /repo" in out.stderr and "64 MB on /shm" in out.stderr
