"""Expert datasets: the zero-action cut, bit-for-bit regeneration, files that check themselves."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from conftest import SMALL_GROUP

from mvt_jax.data import group as group_data
from mvt_jax.data import store

DATA = group_data.GroupDataConfig(
    num_runs=6, steps_per_run=12, heading_reset_probs=(0.3, 0.5), zero_action_target=5
)


@pytest.fixture(scope="module")
def dataset():
    return group_data.collect(SMALL_GROUP, DATA, seed=7)


def test_cut_zero_actions_hits_its_target():
    actions = np.array([0.0, 0.5, 0.0, 0.0, -0.3, 0.0, 0.0, 1.0, 0.0, 0.0])
    keep = group_data.cut_zero_actions(actions, 3, jax.random.PRNGKey(0))
    assert np.sum(actions[keep] == 0.0) == 3
    assert set(np.flatnonzero(actions != 0.0)) <= set(keep)
    assert np.all(np.diff(keep) > 0)
    assert len(group_data.cut_zero_actions(actions, -1, jax.random.PRNGKey(0))) == 10
    assert len(group_data.cut_zero_actions(actions, 50, jax.random.PRNGKey(0))) == 10


def test_collected_dataset_shapes_and_counts(dataset):
    arrays, counts = dataset
    size = SMALL_GROUP.image_size
    total = arrays["action"].size
    assert arrays["image"].shape == (total, size, size, 3) and arrays["image"].dtype == np.uint8
    assert arrays["privileged_state"].shape == (total, 5)
    for index, p in enumerate(DATA.heading_reset_probs):
        assert counts[f"p{p}/collected"] == DATA.num_runs * DATA.steps_per_run
        zeros = counts[f"p{p}/zero_collected"]
        assert counts[f"p{p}/zero_kept"] == min(DATA.zero_action_target, zeros)
        assert np.sum(arrays["source"] == index) == counts[f"p{p}/kept"]
    # Every label is the expert's command for the image it comes with.
    error = arrays["privileged_state"][:, 0]
    expected = np.where(np.abs(error) < SMALL_GROUP.zero_threshold, 0.0, error)
    np.testing.assert_allclose(arrays["action"], expected, atol=1e-6)


def test_heading_re_randomisation_happens_at_the_configured_rate():
    """With p = 1 every step starts from a random heading, so few labels are zero."""
    cfg = group_data.GroupDataConfig(
        num_runs=6, steps_per_run=12, heading_reset_probs=(0.0, 1.0), zero_action_target=-1
    )
    arrays, counts = group_data.collect(SMALL_GROUP, cfg, seed=0)
    never, always = counts["p0.0/zero_collected"], counts["p1.0/zero_collected"]
    assert never > 3 * always


def test_same_config_and_seed_regenerate_bit_for_bit(dataset):
    again, _ = group_data.collect(SMALL_GROUP, DATA, seed=7)
    assert store.checksum(again) == store.checksum(dataset[0])
    other, _ = group_data.collect(SMALL_GROUP, DATA, seed=8)
    assert store.checksum(other) != store.checksum(dataset[0])


def test_saved_metadata_regenerates_the_same_dataset(dataset, tmp_path):
    from mvt_jax import config as config_lib

    arrays, _ = dataset
    meta = {"seed": 7, "env": config_lib.to_dict(SMALL_GROUP), "data": config_lib.to_dict(DATA)}
    store.save(tmp_path / "ds", arrays, meta)
    _, saved = store.load(tmp_path / "ds")
    again, _ = group_data.regenerate(saved)
    assert store.checksum(again) == saved["checksum"]


def test_store_round_trip_and_corruption_is_detected(dataset, tmp_path):
    arrays, _ = dataset
    written = store.save(tmp_path / "ds", arrays, {"seed": 7})
    path = tmp_path / "ds.npz"
    loaded, meta = store.load(path)
    assert meta == written
    assert meta["seed"] == 7 and store.checksum(loaded) == meta["checksum"]
    assert not list(tmp_path.glob("*.tmp"))  # written atomically
    side = tmp_path / "ds.json"
    side.write_text(json.dumps(dict(meta, checksum="0" * 64)))
    with pytest.raises(ValueError, match="checksum"):
        store.load(path)
