"""`artpose data make` and `artpose data show`: tiny runs through the real command line."""
from __future__ import annotations

import json
import sys

import pytest
from typer.testing import CliRunner

from artpose.cli import app, main

pytest.importorskip("artpose.shapes")


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "bench"
    result = CliRunner().invoke(app, ["data", "make", "--out", str(out), "--categories", "laptop,drawer",
                                      "--instances", "2", "--views", "1", "--seed", "2", "--max-points", "300"])
    assert result.exit_code == 0, result.output
    return out, result.output


def test_data_make_writes_the_asked_split(made):
    out, output = made
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["seed"] == 2
    assert manifest["config"]["categories"] == ["laptop", "drawer"]
    assert manifest["config"]["max_points"] == 300
    assert len(manifest["cases"]) == 4
    assert "4 cases (train 2, val 0, test 2)" in output


def test_data_show_prints_the_table_and_writes_a_png(made, tmp_path):
    out, _ = made
    png = tmp_path / "preview.png"
    result = CliRunner().invoke(app, ["data", "show", str(out), "--split", "all", "--case", "drawer_000_v00",
                                      "--out", str(png)])
    assert result.exit_code == 0, result.output
    assert "laptop" in result.output and "drawer" in result.output and "pts/part" in result.output
    assert "preview of drawer_000_v00" in result.output
    assert png.read_bytes()[:4] == b"\x89PNG"
    default = CliRunner().invoke(app, ["data", "show", str(out)])
    assert default.exit_code == 0 and (out / "preview.png").is_file()


@pytest.mark.parametrize("argv, expected", [
    (["data", "show", "{tmp}/missing"], "manifest.json"),
    (["data", "make", "--out", "{tmp}/x", "--categories", "teapot"], "expected names from"),
    (["data", "show", "{made}", "--case", "nope"], "expected a case id"),
])
def test_bad_input_is_one_line_and_exit_code_2(made, tmp_path, monkeypatch, capsys, argv, expected):
    argv = [a.format(tmp=tmp_path, made=made[0]) for a in argv]
    monkeypatch.setattr(sys, "argv", ["artpose", *argv])
    with pytest.raises(SystemExit) as exit_info:
        main()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("artpose: error:") and expected in err and "\n" not in err
