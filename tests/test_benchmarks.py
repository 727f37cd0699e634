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
