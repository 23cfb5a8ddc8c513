"""The command line end to end (subprocesses, as a user runs it)."""

import json
import subprocess
import sys


def run(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "workbench", *args], capture_output=True, text=True, cwd=cwd
    )


def test_verify_sphere_writes_results_and_passes_petsc_options(tmp_path):
    out = tmp_path / "v"
    proc = run(
        "verify",
        "sphere",
        "--size",
        "0.4",
        "--steps",
        "4",
        "--out",
        str(out),
        "--no-progress",
        "-snes_monitor",
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads((out / "sphere.json").read_text())
    assert result["status"] == "complete"
    assert len(result["pressure"]) == 5
    assert (out / "sphere.png").stat().st_size > 10_000
    assert (out / "workbench.log").exists()
    # -snes_monitor reached the prefixed solver: one line per Newton iteration (and the start).
    monitor_lines = proc.stdout.count("SNES Function norm")
    assert monitor_lines >= result["newton_iterations"]


def test_unknown_setting_is_a_clear_error(tmp_path):
    proc = run("verify", "sphere", "--set", "sphere.bogus=1", "--out", str(tmp_path))
    assert proc.returncode == 2
    assert "unknown setting 'sphere.bogus'" in proc.stderr
    assert "kappa_over_mu" in proc.stderr  # the known keys are listed


def test_bad_value_names_the_parameter_and_range(tmp_path):
    proc = run("verify", "sphere", "--set", "sphere.kappa_over_mu=-3", "--out", str(tmp_path))
    assert proc.returncode == 2
    assert "sphere.kappa_over_mu = -3" in proc.stderr
    assert "valid range" in proc.stderr
