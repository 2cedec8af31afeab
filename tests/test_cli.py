"""The CLI surface: help, version, exit codes, doctor, and the installed package layout."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from mocapkit import __version__
from mocapkit.cli.app import app

from conftest import REPO

runner = CliRunner()
COMMANDS = ("convert", "merge", "inspect", "validate", "export", "doctor", "train", "encode",
            "sample", "d4rl", "run", "quickstart", "plot", "compare", "rollout", "lowlevel-report",
            "plan")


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
    policy = resources.files("mocapkit").joinpath("assets/antgoal")  # the shipped ant
    assert {"policy.pt", "config.json", "metrics.json", "command.txt"} <= {
        entry.name for entry in policy.iterdir()}


def test_every_package_is_installed():
    """pyproject.toml lists every package folder (a missing one breaks `pip install .` only)."""
    import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"][
        "packages"])
    folders = {"mocapkit." + ".".join(p.parent.relative_to(REPO / "mocapkit").parts)
               for p in (REPO / "mocapkit").rglob("__init__.py")}
    folders = {f.rstrip(".") for f in folders} | {"mocapkit.cli", "mocapkit.pipelines"}
    assert folders == listed


@pytest.mark.slow
def test_the_tests_run_against_a_plain_install(tmp_path):
    """`pip install .` (not editable), then `python -m pytest` from the repository: the tests
    collect and import the installed package (whose mocapkit.cli / .pipelines the source
    folder does not hold)."""
    import shutil
    import site

    copy = tmp_path / "repo"
    shutil.copytree(REPO, copy, ignore=shutil.ignore_patterns(
        ".git", ".venv", "*.egg-info", "build", "__pycache__", ".ruff_cache", ".pytest_cache",
        "runs"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", "--system-site-packages",
                    str(venv)], check=True)
    packages = next((venv / "lib").glob("python*/site-packages"))
    (packages / "this-environment.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    python = str(venv / "bin" / "python")
    subprocess.run([sys.executable, "-m", "pip", "--python", python, "install", "--no-deps",
                    "--no-build-isolation", "--no-index", "-q", str(copy)], check=True,
                   capture_output=True)
    collected = subprocess.run([python, "-m", "pytest", "--collect-only", "-q", "-m",
                                "slow or not slow", "-p", "no:cacheprovider"], cwd=copy,
                               capture_output=True, text=True)
    assert collected.returncode == 0, collected.stdout[-3000:]
    count = int(re.search(r"(\d+) tests collected", collected.stdout).group(1))
    assert count > 300 and "ERROR" not in collected.stdout
    which = subprocess.run([python, "-c", "import sys; sys.path.remove(''); import mocapkit.cli, "
                            "mocapkit.pipelines; print(mocapkit.cli.__file__)"], cwd=copy,
                           capture_output=True, text=True, check=True)
    assert str(packages) in which.stdout
    ran = subprocess.run([python, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          "tests/test_cli.py", "-k", "version or generic_names"], cwd=copy,
                         capture_output=True, text=True)
    assert ran.returncode == 0, ran.stdout[-3000:]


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


def _leaf_commands():
    """(path, click command) of every leaf command."""
    import typer

    def walk(group, prefix=()):
        for name, command in group.commands.items():
            if hasattr(command, "commands"):
                yield from walk(command, prefix + (name,))
            else:
                yield prefix + (name,), command
    return list(walk(typer.main.get_command(app)))


def test_one_flag_vocabulary():
    """Same long name = same type and default (required options aside) in every command; one
    short alias = one long name; every flag used by several commands has a row in the flag
    table (docs/flags.md, linked from the README)."""
    from collections import defaultdict

    from typer.core import TyperArgument

    types, defaults, shorts, users = (defaultdict(set) for _ in range(4))
    for path, command in _leaf_commands():
        for param in command.params:
            if isinstance(param, TyperArgument):
                continue
            long = next(o for o in param.opts + param.secondary_opts if o.startswith("--"))
            users[long].add(path)
            types[long].add(param.bare_type())
            if not param.required:
                defaults[long].add(repr(param.default))
            for short in (o for o in param.opts if not o.startswith("--")):
                shorts[short].add(long)
    assert {k: v for k, v in types.items() if len(v) > 1} == {}
    assert {k: v for k, v in defaults.items() if len(v) > 1} == {}
    assert {k: v for k, v in shorts.items() if len(v) > 1} == {}
    vocabulary = (REPO / "docs" / "flags.md").read_text()  # linked from the README
    shared = sorted(name for name, paths in users.items() if len(paths) > 1)
    missing = [name for name in shared if f"| `{name}" not in vocabulary]
    assert not missing, f"flags shared by several commands without a docs/flags.md row: {missing}"


def test_every_command_has_a_readme_row_and_help_keeps_its_placeholders():
    readme = (REPO / "README.md").read_text()
    for path, command in _leaf_commands():
        assert f"| `mocapkit {' '.join(path)}" in readme, f"no README row for {path}"
        texts = [command.help or ""] + [getattr(p, "help", "") or "" for p in command.params]
        # markdown help rendering drops <...> as HTML: placeholders are written in capitals
        assert not [t for t in texts if re.search(r"<[A-Za-z][^<>]*>", t)], path
