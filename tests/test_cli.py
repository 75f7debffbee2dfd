"""CLI skeleton: help, version, config handling and the one-line error path (exit 2)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from pipeline import __version__
from pipeline.cli import main


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline", *args], capture_output=True, text=True, timeout=120)


def test_help_and_version(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert __version__ in capsys.readouterr().out
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "COMMAND" in capsys.readouterr().out


def test_no_command_is_exit_2(capsys):
    assert main([]) == 2


def test_unknown_command_one_line_exit_2():
    proc = run_cli("frobnicate")
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "invalid choice" in lines[0] and "--help" in lines[0]
    assert "Traceback" not in proc.stderr


def test_bad_config_key_one_line_exit_2():
    proc = run_cli("config", "--set", "register.nope=1")
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "register.nope" in lines[0]


def test_missing_config_file_one_line(tmp_path):
    proc = run_cli("--config", str(tmp_path / "none.yaml"), "config")
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "none.yaml" in proc.stderr


def test_global_options_after_subcommand(capsys):
    assert main(["config", "--set", "register.seed=42"]) == 0
    assert "seed: 42" in capsys.readouterr().out


def test_config_defaults_command(capsys):
    from pipeline.config import defaults_yaml

    assert main(["config", "--defaults"]) == 0
    assert capsys.readouterr().out == defaults_yaml()


def test_missing_input_file_is_one_line(tmp_path):
    proc = run_cli("run", str(tmp_path / "nope.mp4"), "--intrinsics", str(tmp_path / "c.yaml"), "--out", str(tmp_path / "r"))
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "nope.mp4" in lines[0] and "not found" in lines[0]


def test_all_commands_registered(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for name in ("run", "demo", "phantom", "reconstruct", "ct", "ct-mesh", "register", "report", "errormap", "export",
                 "config", "batch", "phantom-cohort"):
        assert name in out, f"sub-command {name} missing from --help"


@pytest.mark.parametrize("alias, name", [("ct-mesh", "ct"), ("errormap", "report")])
def test_earlier_command_names_are_aliases(capsys, alias, name):
    """An earlier name runs the same command, and its usage and errors name the command as typed."""
    from pipeline.cli import build_parser

    parser = build_parser()
    args = parser.parse_args([alias, "in.ply", "--out", "o"])
    assert args._module is parser.parse_args([name, "in.ply", "--out", "o"])._module
    assert args._module.__name__ == f"pipeline.cli.{name}"
    with pytest.raises(SystemExit) as exc:
        main([alias])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"endorecon {alias}: error: ") and f"'endorecon {alias} --help'" in err[0]


#: every command that writes an output folder, with its other required arguments (the inputs need
#: not exist: the --out check comes first)
OUT_COMMANDS = {
    "run": ["in.mp4", "--intrinsics", "calib.yaml"],
    "demo": [],
    "phantom": [],
    "reconstruct": ["in.mp4", "--intrinsics", "calib.yaml"],
    "ct": ["ct.stl"],
    "ct-mesh": ["ct.stl"],
    "register": ["cloud.ply", "--ct", "ct_mesh.ply"],
    "report": ["cloud.ply"],
    "errormap": ["cloud.ply"],
    "export": ["runs/x", "--slicer"],  # its output folder option is --slicer
    "batch": ["cohort.yaml"],
    "phantom-cohort": [],
}


@pytest.mark.parametrize("nested", [False, True], ids=["file", "under-file"])
@pytest.mark.parametrize("command", sorted(OUT_COMMANDS))
def test_out_naming_a_file_is_one_line_exit_2(tmp_path, capsys, monkeypatch, command, nested):
    monkeypatch.chdir(tmp_path)
    blocker = tmp_path / "results.txt"
    blocker.write_text("not a folder\n", encoding="utf-8")
    out = blocker / "run" if nested else blocker
    args = OUT_COMMANDS[command]
    args = [*args, str(out)] if args[-1:] == ["--slicer"] else [*args, "--out", str(out)]
    assert main([command, *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert str(blocker) in err[0] and "is a file, not a folder" in err[0], err[0]
    assert blocker.read_text(encoding="utf-8") == "not a folder\n"  # untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.txt"]  # nothing else created


def test_out_existing_folder_still_accepted(tmp_path):
    from pipeline.io_utils import check_output_dir

    check_output_dir(tmp_path)  # an existing folder (a rerun resumes there)
    check_output_dir(tmp_path / "new" / "deeper")  # a folder to be created
    check_output_dir(None)
