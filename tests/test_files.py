"""Atomic writes (a reader finds the old file or the whole new one) and logs that survive a
writer killed mid-line."""

from __future__ import annotations

import json
from unittest import mock

import matplotlib.pyplot as plt
import numpy as np
import pytest
from PIL import Image

from mvt_jax import files, viz


def test_a_write_that_fails_midway_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "model.json"
    files.write_json(path, {"epoch": 1})

    def torn(f):
        f.write(b'{"epoch": 2, "tr')
        raise KeyboardInterrupt  # the process killed mid-write

    with pytest.raises(KeyboardInterrupt):
        files.atomic_write(path, torn)
    assert json.loads(path.read_text()) == {"epoch": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["model.json"]


def test_a_failed_first_write_leaves_nothing_and_a_good_one_replaces_the_file(tmp_path):
    path = tmp_path / "eval.json"

    def full_disk(f):
        f.write(b"{")
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        files.atomic_write(path, full_disk)
    assert not list(tmp_path.iterdir())
    files.write_json(path, {"rows": [1]})
    files.write_json(path, {"rows": [1, 2]})
    assert json.loads(path.read_text()) == {"rows": [1, 2]}
    files.write_text(tmp_path / "report.md", "# run\n")
    assert (tmp_path / "report.md").read_text() == "# run\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval.json", "report.md"]


def test_a_figure_or_gif_killed_mid_save_leaves_the_old_one(tmp_path):
    """The figures are written like the JSON: report.md never links a torn PNG or GIF."""
    frames = np.zeros((3, 4, 4, 3))
    gif = viz.save_gif(frames, tmp_path / "rollout-cnn.gif")
    old = gif.read_bytes()

    def killed_mid_save(image, f, **kwargs):
        f.write(b"GIF89a")
        raise KeyboardInterrupt

    with mock.patch.object(Image.Image, "save", killed_mid_save), pytest.raises(KeyboardInterrupt):
        viz.save_gif(frames + 1.0, gif)
    assert gif.read_bytes() == old

    fig = plt.figure()
    fig.savefig = lambda f, **kwargs: (f.write(b"\x89PNG"), 1 / 0)
    with pytest.raises(ZeroDivisionError):
        viz.save_figure(fig, tmp_path / "vae1_losses.png")
    assert [p.name for p in tmp_path.iterdir()] == ["rollout-cnn.gif"]


def test_a_log_torn_by_a_killed_writer_keeps_every_whole_record(tmp_path):
    path = tmp_path / "progress.jsonl"
    files.append_jsonl(path, {"step": 1})
    with open(path, "a") as f:
        f.write('{"step": 2, "eval/episode_rew')  # the process killed mid-line
    files.append_jsonl(path, {"step": 3})  # the resumed run's first record
    assert files.read_jsonl(path) == [{"step": 1}, {"step": 3}]
    assert path.read_text().splitlines()[2] == '{"step": 3}'


def test_keep_jsonl_rewrites_the_log_with_the_records_kept(tmp_path):
    path = tmp_path / "progress.jsonl"
    assert files.keep_jsonl(path, lambda r: True) == ([], 0) and not path.exists()
    path.write_text('{"step": 1}\n{"step": 2}\n{"step": 3}\n{"step": 4, "ev')
    kept = [{"step": 1}, {"step": 3}]
    assert files.keep_jsonl(path, lambda r: r["step"] != 2) == (kept, 2)  # one refused, one torn
    assert path.read_text() == '{"step": 1}\n{"step": 3}\n'
    before = path.stat().st_mtime_ns
    assert files.keep_jsonl(path, lambda r: True) == (kept, 0)
    assert path.stat().st_mtime_ns == before
