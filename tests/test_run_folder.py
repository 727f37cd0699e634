"""Reopening a run folder: the same config resumes, a different one is refused."""

from __future__ import annotations

import dataclasses
import json

import pytest

from mvt_jax import pipeline
from mvt_jax.run_folder import open_run


def test_a_folder_from_before_a_new_config_field_reopens_but_other_settings_do_not(tmp_path):
    cfg = dataclasses.replace(pipeline.make_config("cpu-smoke"), run_dir=str(tmp_path / "run"))
    path = open_run(cfg) / "config.json"
    saved = json.loads(path.read_text())

    # Written before ppo.max_grad_norm existed: its default is what that run used.
    del saved["ppo"]["max_grad_norm"]
    path.write_text(json.dumps(saved))
    assert open_run(cfg) == tmp_path / "run"
    assert json.loads(path.read_text())["ppo"]["max_grad_norm"] == 0.0  # rewritten in full

    for change in ({"seed": 7}, {"removed_field": 1}):
        path.write_text(json.dumps({**saved, **change}))
        with pytest.raises(ValueError, match="different config"):
            open_run(cfg)


def test_a_peg_folder_reopens_with_more_representations_but_not_fewer(tmp_path):
    run = ["task=peg", f"run_dir={tmp_path / 'peg'}"]
    first = pipeline.make_config("cpu-smoke", run + ["representations=full,no_vision"])
    path = open_run(first) / "config.json"
    more = pipeline.make_config("cpu-smoke", run + ["representations=full,no_vision,deterministic"])
    assert open_run(more) == tmp_path / "peg"  # the finished two are reused, one is added
    assert json.loads(path.read_text())["representations"] == ["full", "no_vision", "deterministic"]
    for refused in (
        ["representations=full"],
        ["representations=full,deterministic,no_vision", "seed=3"],
    ):
        with pytest.raises(ValueError, match="only representations may gain entries"):
            open_run(pipeline.make_config("cpu-smoke", run + refused))
    # The group task's config names nothing growable.
    group = dataclasses.replace(pipeline.make_config("cpu-smoke"), run_dir=str(tmp_path / "g"))
    open_run(group)
    with pytest.raises(ValueError, match="same settings or choose"):
        open_run(dataclasses.replace(group, seed=3))
