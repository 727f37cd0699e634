"""CPU-sized runs of the benchmark scripts: they must not crash (their speed is not checked)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(script: str, *args: str, tmp_path: Path) -> dict:
    out = tmp_path / "result.json"
    cmd = [sys.executable, str(ROOT / "benchmarks" / script), *args, "--json", str(out)]
    subprocess.run(cmd, check=True, cwd=ROOT, capture_output=True, timeout=300)
    return json.loads(out.read_text())


def test_render_throughput_runs(tmp_path):
    result = _run(
        "render_throughput.py",
        *("--worlds", "2", "--sizes", "16", "--frames", "1", "--reps", "1"),
        *("--opengl-frames", "2"),
        tmp_path=tmp_path,
    )
    (row,) = result["rows"]
    assert row["error"] is None and row["images_per_s"] > 0
    assert row["mjx_ray_depth_images_per_s"] > 0
    assert row["ratio_to_mjx_ray"] > 0
    assert result["visible_geoms"] == 16


def test_peg_env_throughput_runs(tmp_path):
    result = _run(
        "peg_env_throughput.py",
        *("--worlds", "2", "--steps", "1", "--reps", "1", "--shapes", "square"),
        *("--c-worlds", "4", "--opengl-frames", "2", "--image-size", "16"),
        tmp_path=tmp_path,
    )
    assert [row["images"] for row in result["rows"]] == [False, True]
    for row in result["rows"]:
        assert row["control_steps_per_s"] > 0 and row["c_physics_steps_per_s"] > 0


def test_run_all_appends_sections_and_draws_the_scaling_plot(tmp_path):
    results = tmp_path / "RESULTS.md"
    results.write_text("# Benchmark results\n")
    cmd = [
        sys.executable,
        str(ROOT / "benchmarks" / "run_all.py"),
        "--only",
        "group_env_throughput",
        "--out",
        str(tmp_path),
        "--results",
        str(results),
    ]
    subprocess.run(cmd, check=True, cwd=ROOT, capture_output=True, timeout=300)
    text = results.read_text()
    assert text.startswith("# Benchmark results\n")  # appended, never rewritten
    assert "#### group_env_throughput" in text and "env_steps_per_s" in text
    assert "`python benchmarks/group_env_throughput.py --worlds 4 16" in text
    assert (tmp_path / "scaling.png").stat().st_size > 0
    (result,) = json.loads((tmp_path / "all.json").read_text())
    assert [row["worlds"] for row in result["rows"]] == [4, 16]


def test_run_all_reports_a_failed_script_instead_of_hiding_it():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import run_all

    failed = {"benchmark": "x", "command": "python benchmarks/x.py", "failed": "exit 1: boom"}
    section = run_all.markdown_section(failed, "jax 0")
    assert "Did not finish: exit 1: boom" in section and "`python benchmarks/x.py`" in section
