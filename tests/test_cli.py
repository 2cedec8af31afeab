"""The CLI surface: help, version, exit codes, doctor, and the installed package layout."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from mocapkit import __version__
from mocapkit.cli.app import app

runner = CliRunner()
COMMANDS = ("convert", "merge", "inspect", "validate", "export", "doctor", "train", "encode",
            "sample", "d4rl", "run", "quickstart", "plot")


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.strip() == f"mocapkit {__version__}"


def _command_paths(group, prefix=()):
    """Every leaf command of the command tree, as argument tuples."""
    for name, command in group.commands.items():
        if hasattr(command, "commands"):  # a group
            yield from _command_paths(command, prefix + (name,))
        else:
            yield prefix + (name,)


def test_help_lists_every_command_with_an_example():
    import typer

    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for command in COMMANDS:
        assert command in result.output
    paths = list(_command_paths(typer.main.get_command(app)))
    assert {path[0] for path in paths} == set(COMMANDS)
    assert ("train", "vae") in paths and ("run", "humanoid") in paths
    for path in paths:
        sub = runner.invoke(app, [*path, "--help"])
        assert sub.exit_code == 0, path
        assert "Example: mocapkit " + " ".join(path) in " ".join(sub.output.split()), path


def test_unknown_command_and_bad_flags_are_usage_errors():
    assert runner.invoke(app, ["frobnicate"]).exit_code == 2
    assert runner.invoke(app, ["inspect", "--no-such-flag"]).exit_code == 2


def test_missing_dataset_is_a_one_line_error(tmp_path):
    result = runner.invoke(app, ["inspect", str(tmp_path / "nothing")])
    assert result.exit_code == 1
    assert "nothing" in result.output and "no such file" in result.output


def test_generic_names_are_not_installed(tmp_path):
    for name in ("cli", "pipelines"):
        probe = subprocess.run([sys.executable, "-c", f"import {name}"], cwd=tmp_path,
                               capture_output=True, text=True)
        assert probe.returncode != 0 and "ModuleNotFoundError" in probe.stderr
    probe = subprocess.run([sys.executable, "-c", "import mocapkit.cli.app, mocapkit.pipelines"],
                           cwd=tmp_path, capture_output=True, text=True)
    assert probe.returncode == 0, probe.stderr


def test_package_data_is_installed():
    from importlib import resources

    subsets = resources.files("mocapkit").joinpath("assets/subsets")
    assert len(subsets.joinpath("cmu_locomotion_small.txt").read_text().split()) == 212


@pytest.fixture(scope="module")
def doctor_report():
    completed = subprocess.run([sys.executable, "-m", "mocapkit.cli.app", "doctor", "--json"],
                               capture_output=True, text=True, timeout=300)
    return completed.returncode, json.loads(completed.stdout)


def test_doctor_runs_the_three_compatibility_checks(doctor_report):
    code, report = doctor_report
    checks = {c["name"]: c for c in report["checks"]}
    for name in ("dm_control mocap loader + tracking", "FrankaKitchen-v1",
                 "AntMaze_Medium_Diverse_GR-v4"):
        assert checks[name]["ok"], checks[name]["detail"]
        assert checks[name]["required"]
    assert "MultiClipMocapTracking reset + step" in checks["dm_control mocap loader + tracking"][
        "detail"]
    for package in ("torch", "mujoco", "dm_control", "protobuf", "h5py", "mcap", "minari",
                    "gymnasium", "gymnasium-robotics"):
        assert checks[package]["ok"] and checks[package]["detail"][0].isdigit()
    assert checks["protobuf"]["detail"].startswith("5.")
    assert checks["mujoco"]["detail"] == "3.3.7"
    assert code == 0 and report["ok"]


def test_doctor_reports_a_failing_check():
    from mocapkit import doctor

    def broken():
        raise RuntimeError("simulated break")

    result = doctor._guarded("probe", broken)
    assert not result.ok and "RuntimeError: simulated break" in result.detail
