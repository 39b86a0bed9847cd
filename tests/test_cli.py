"""``python -m grasp_demo``: help, argument errors, determinism, lazy commands."""

from __future__ import annotations

import subprocess
import sys
import types
from pathlib import Path

import pytest

from grasp_demo import cli
from grasp_demo.data.dataset_io import read_manifest
from grasp_demo.world.sampler import family_names

REPO = Path(__file__).resolve().parents[1]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "grasp_demo", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def _tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_help_lists_the_commands() -> None:
    result = _run("--help")
    assert result.returncode == 0, result.stderr
    for command in ("generate", "train", "evaluate", "predict", "compare"):
        assert command in result.stdout


def test_generate_help_lists_options_and_families(capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["generate", "--help"]) == 0
    out = capsys.readouterr().out
    for option in ("--out", "--n", "--views", "--size", "--seed", "--balanced", "--margins",
                   "--families", "--jitter", "--workers", "--overwrite"):
        assert option in out
    assert all(name in out for name in family_names())


def test_generate_is_byte_identical_across_runs_and_workers(tmp_path: Path) -> None:
    base = ["generate", "--n", "4", "--size", "32", "--views", "2", "--seed", "9", "--quiet"]
    first = _run(*base, "--out", str(tmp_path / "a"), "--workers", "1")
    assert first.returncode == 0, first.stderr
    assert cli.main([*base, "--out", str(tmp_path / "b"), "--workers", "2"]) == 0
    a = _tree_bytes(tmp_path / "a")
    assert len(read_manifest(tmp_path / "a")) == 4 and len(a) == 4 * 2 + 2
    assert a == _tree_bytes(tmp_path / "b")


def test_renderer_variants_change_the_views_and_nothing_else(tmp_path: Path) -> None:
    import json
    base = ["generate", "--n", "3", "--size", "24", "--views", "2", "--seed", "4", "--quiet",
            "--workers", "1"]
    assert cli.main([*base, "--out", str(tmp_path / "a")]) == 0
    assert cli.main([*base, "--out", str(tmp_path / "b"), "--supersample", "2",
                     "--object-texture", "--facets", "12"]) == 0
    assert cli.main([*base, "--out", str(tmp_path / "c"), "--hard-appearance"]) == 0
    plain = read_manifest(tmp_path / "a")
    assert plain == read_manifest(tmp_path / "b")  # the same scenes and labels
    a, b = _tree_bytes(tmp_path / "a"), _tree_bytes(tmp_path / "b")
    pngs = [k for k in a if k.endswith(".png")]
    assert any(a[k] != b[k] for k in pngs)
    info = json.loads((tmp_path / "b" / "info.json").read_text())
    assert (info["options"]["supersample"], info["options"]["object_texture"],
            info["options"]["facets"]) == (2, True, 12)
    hard = read_manifest(tmp_path / "c")  # the same geometry and labels, another appearance
    for p, q in zip(plain, hard):
        assert (p.label, p.valid) == (q.label, q.valid)
        assert {k: v for k, v in p.scene.items() if k != "appearance"} == {
            k: v for k, v in q.scene.items() if k != "appearance"}
        app = q.scene["appearance"]
        assert (app["noise_sigma"], app["blur_sigma"], app["ambient"]) == (0.03, 1.0, 0.5)
        assert abs(abs(app["albedo_object"] - app["albedo_table"]) - 0.15) < 1e-5
        assert app["light_azimuth_deg"] == p.scene["appearance"]["light_azimuth_deg"]


@pytest.mark.parametrize("args, message", [
    (["--views", "13"], "argument --views: must be from 1 to 12, got 13"),
    (["--views", "0"], "argument --views: must be from 1 to 12, got 0"),
    (["--views", "six"], "argument --views: expected an integer, got 'six'"),
    (["--size", "0"], "argument --size: must be from 1"),
    (["--n", "0"], "argument --n: must be at least 1, got 0"),
    (["--seed", "-3"], "argument --seed: must be at least 0"),
    (["--workers", "0"], "argument --workers: must be from 1"),
    (["--supersample", "5"], "argument --supersample: must be from 1 to 4, got 5"),
    (["--facets", "4"], "argument --facets: facets must be 0 (exact surfaces) or a multiple of 4 "
                        "from 8 to 64 segments around, got 4"),
    (["--facets", "10"], "argument --facets: facets must be 0 (exact surfaces) or a multiple of "
                         "4 from 8 to 64 segments around, got 10"),
    (["--families", "box,teapot"], "unknown family teapot; choose from: "),
    (["--families", " , "], "no family given; choose from: "),
])
def test_bad_arguments_exit_2_with_a_clear_message(args: list[str], message: str, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture) -> None:
    argv = ["generate", "--out", str(tmp_path / "ds"), "--n", "2", *args]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    if "families" in args[0]:
        assert ", ".join(family_names()) in err
    assert not (tmp_path / "ds").exists()


def test_bad_argument_from_the_real_entry_point(tmp_path: Path) -> None:
    result = _run("generate", "--out", str(tmp_path / "ds"), "--n", "2", "--families", "teapot")
    assert result.returncode == 2
    assert "choose from: " + ", ".join(family_names()) in result.stderr
    assert "Traceback" not in result.stderr


def test_missing_required_arguments(capsys: pytest.CaptureFixture) -> None:
    assert cli.main(["generate", "--n", "2"]) == 2
    assert "--out" in capsys.readouterr().err
    assert cli.main([]) == 2
    assert "COMMAND" in capsys.readouterr().err


def test_existing_folder_is_refused_with_exit_1(tmp_path: Path,
                                                capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "ds"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    assert cli.main(["generate", "--out", str(out), "--n", "1", "--size", "16", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "not empty" in err and "Traceback" not in err
    assert (out / "notes.txt").read_text() == "keep me"


def test_lazy_command_missing_module_gives_a_clear_error(monkeypatch: pytest.MonkeyPatch,
                                                         capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setitem(cli.LAZY_COMMANDS, "train", ("grasp_demo._no_such_module", "train"))
    assert cli.main(["train", "--data", "x"]) == 2
    err = capsys.readouterr().err
    assert "command 'train' is not available" in err and "grasp_demo._no_such_module" in err


def test_lazy_command_is_imported_only_when_it_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list = []
    fake = types.ModuleType("grasp_demo._fake_predict")
    fake.add_arguments = lambda p: p.add_argument("--views-dir", required=True)
    fake.main = lambda args: calls.append(args.views_dir) or 0
    monkeypatch.setitem(sys.modules, "grasp_demo._fake_predict", fake)
    monkeypatch.setitem(cli.LAZY_COMMANDS, "predict", ("grasp_demo._fake_predict", "predict"))
    monkeypatch.setitem(cli.LAZY_COMMANDS, "train", ("grasp_demo._no_such_module", "train"))
    assert cli.main(["predict", "--views-dir", "somewhere"]) == 0  # train's absence is no matter
    assert calls == ["somewhere"]
    broken = types.ModuleType("grasp_demo._fake_broken")
    monkeypatch.setitem(sys.modules, "grasp_demo._fake_broken", broken)
    monkeypatch.setitem(cli.LAZY_COMMANDS, "evaluate", ("grasp_demo._fake_broken", "evaluate"))
    with pytest.raises(cli.CommandUnavailable, match="does not define add_arguments and main"):
        cli.build_parser(["evaluate"])
