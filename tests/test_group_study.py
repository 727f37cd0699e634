"""Ma's models and training procedures on tiny inputs (CPU)."""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mvt_jax import epoch_checkpoint, evaluate, files, losses, pretrain
from mvt_jax.epoch_checkpoint import EpochCheckpoint
from mvt_jax.images import to_float_images
from mvt_jax.models.cnn import CNNPolicy, ConvConfig
from mvt_jax.models.conv_vae import VAE, VAEConfig, depth_to_space
from mvt_jax.tasks import group_figures, group_study

SIZE = 32
CFG = group_study.StudyConfig(epochs=3, image_epochs=2, batch_size=8, learning_rate=1e-3)


@pytest.fixture(scope="module")
def tiny_data():
    """32 images where the action is a known function of the picture (a bright column)."""
    rng = np.random.default_rng(0)
    images = np.zeros((32, SIZE, SIZE, 3), np.uint8)
    columns = rng.integers(0, SIZE, 32)
    images[np.arange(32), :, columns, 0] = 255
    actions = (columns / SIZE * 2 - 1).astype(np.float32)
    arrays = {
        "image": images,
        "action": actions,
        "source": np.zeros(32, np.int32),
        "run": np.arange(32, dtype=np.int32) // 4,
    }
    data = {"images": jnp.asarray(images), "targets": jnp.asarray(actions)}
    return arrays, data


def _batch_terms(model, *args):
    """group_study.terms_fn(model, *args) as pretrain takes it: on an image_batch."""
    terms = group_study.terms_fn(model, *args)
    return lambda params, batch, rng, train: terms(
        params, batch["images"], batch["targets"], rng, train
    )


def _train(name, data, phases=None, params=None, study=CFG, **fit_args):
    """Trains model `name` of `study` on 24 of the tiny samples (validating on 8) from params or
    an init (fit_args: pretrain.fit's checkpoint, log ...)."""
    model = group_study.build_model(name, study, (SIZE, SIZE))
    if params is None:
        params = group_study.init_params(model, (SIZE, SIZE), 0)
    trained, history = pretrain.fit(
        params,
        _batch_terms(model),
        phases or group_study.phases(name, study),
        data,
        np.arange(24),
        np.arange(24, 32),
        learning_rate=study.learning_rate,
        batch_size=study.batch_size,
        l2=study.l2,
        regulariser=losses.l2_penalty,
        seed=0,
        **fit_args,
    )
    return model, params, trained, history


def test_output_shapes_per_table():
    images = jnp.zeros((2, SIZE, SIZE, 3))
    cnn = CNNPolicy(ConvConfig())
    assert cnn.apply(cnn.init(jax.random.PRNGKey(0), images), images).shape == (2,)
    vae = VAE(VAEConfig(), (SIZE, SIZE))
    params = group_study.init_params(vae, (SIZE, SIZE), 0)
    out = vae.apply(params, images, jax.random.PRNGKey(1))
    assert out["mean"].shape == out["log_var"].shape == out["z"].shape == (2, 10)
    assert out["image"].shape == (2, SIZE, SIZE, 3) and out["action"].shape == (2,)
    # Any input size from 16 up decodes back to that size, with either kind of upsampling.
    for upsampling in ("transpose", "subpixel"):
        odd = VAE(VAEConfig(upsampling=upsampling), (40, 24))
        odd_params = group_study.init_params(odd, (40, 24), 0)
        decoded = odd.apply(odd_params, jnp.zeros((1, 40, 24, 3)), jax.random.PRNGKey(0))
        assert decoded["image"].shape == (1, 40, 24, 3), upsampling
    # Table 1 / 2: the trunk's 3x3 stride-2 VALID convolutions and the 2x2 pool.
    trunk = params["params"]["encoder"]["trunk"]
    assert trunk["conv0"]["kernel"].shape == (3, 3, 3, 32)
    assert trunk["conv1"]["kernel"].shape == (3, 3, 32, 64)
    flat = 3 * 3 * 64  # 32 -> conv 15 -> conv 7 -> pool 3
    assert params["params"]["encoder"]["hidden0"]["kernel"].shape == (flat, 64)


def test_subpixel_upsampling_puts_each_low_res_pixel_in_its_2x2_block():
    """The rearrangement after the sub-pixel convolution: channel block k of low-res pixel
    (i, j) becomes high-res pixel (2i + k // 2, 2j + k % 2)."""
    b, h, w, f = 1, 2, 3, 5
    x = jnp.arange(b * h * w * 4 * f, dtype=jnp.float32).reshape(b, h, w, 4 * f)
    up = depth_to_space(x)
    assert up.shape == (b, 2 * h, 2 * w, f)
    for i, j, k in [(0, 0, 0), (1, 2, 3), (0, 1, 2), (1, 0, 1)]:
        np.testing.assert_array_equal(
            up[0, 2 * i + k // 2, 2 * j + k % 2], x[0, i, j, k * f : (k + 1) * f]
        )


def test_kl_is_zero_at_the_prior_and_positive_elsewhere():
    zeros = jnp.zeros((3, 10))
    assert float(losses.kl_to_standard_normal(zeros, zeros)) == pytest.approx(0.0, abs=1e-7)
    # One dim with mean 1 and log-variance 1: -0.5 * (1 + 1 - 1 - e) = 0.5 * (e - 1).
    value = losses.kl_to_standard_normal(jnp.ones((1, 1)), jnp.ones((1, 1)))
    assert float(value) == pytest.approx(0.5 * (np.e - 1.0), rel=1e-6)
    assert float(losses.kl_to_standard_normal(zeros + 0.3, zeros - 0.2)) > 0


def test_free_bits_floor_each_dimension_and_stop_its_gradient():
    # Per dim: mean 0.1 -> KL 0.005 (under the 0.5 floor); mean 2 -> KL 2 (over it).
    mean, log_var = jnp.array([[0.1, 2.0]]), jnp.zeros((1, 2))
    assert float(losses.free_bits_kl(mean, log_var, 0.0)[0]) == pytest.approx(0.005 + 2.0)
    assert float(losses.free_bits_kl(mean, log_var, 0.5)[0]) == pytest.approx(0.5 + 2.0)
    grad = jax.grad(lambda m: losses.free_bits_kl(m, log_var, 0.5)[0])(mean)
    np.testing.assert_allclose(grad, [[0.0, 2.0]])  # d KL / d mean = mean above the floor


def test_l2_penalty_covers_only_convolution_kernels():
    params = {
        "conv0": {"kernel": jnp.ones((2, 2)), "bias": jnp.ones(2)},
        "dense": {"kernel": jnp.ones(3)},
    }
    assert float(losses.l2_penalty(params)) == 4.0


def test_a_few_steps_lower_the_loss(tiny_data):
    _, data = tiny_data
    _, _, _, history = _train("cnn", data)
    assert history[-1]["train/loss/action"] < history[0]["train/loss/action"]


def test_the_joint_vae_learns_the_action_from_its_mean_latent(tiny_data):
    """vae1's training loss decodes a sampled z, too noisy to fall in 3 epochs of 24 samples
    (it rose on init seeds 0 and 5); with this test's settings the held-out action loss of the
    mean latent fell at each of the 3 epochs on seeds 0-5, by 6-15% (RESULTS.md, 2026-12-21)."""
    _, data = tiny_data
    learning = group_study.phases("vae1", dataclasses.replace(CFG, kl_weight=1e-4))
    _, _, _, history = _train("vae1", data, learning)
    val = [record["val/loss/action"] for record in history]
    assert all(np.diff(val) < 0), val
    assert val[-1] < 0.97 * val[0], val


def test_the_augmentation_transforms_each_training_batch(tiny_data):
    """Training through an augmentation that negates the labels is training on negated labels
    (study.augment=dihedral negates them when it mirrors)."""
    _, data = tiny_data
    # No dropout: the augmentation takes its own share of each step's key, changing dropout's.
    study = dataclasses.replace(CFG, epochs=1, cnn=dataclasses.replace(CFG.cnn, dropout=0.0))
    one_epoch = group_study.phases("cnn", study)
    _, _, plain, _ = _train("cnn", data, one_epoch, study=study)

    def negate_labels(batch, rng):
        return {**batch, "targets": -batch["targets"]}

    _, _, negated, _ = _train("cnn", data, one_epoch, study=study, augment=negate_labels)
    flipped = {**data, "targets": -data["targets"]}
    _, _, on_negated, _ = _train("cnn", flipped, one_epoch, study=study)
    jax.tree.map(np.testing.assert_array_equal, negated, on_negated)
    assert not all(jax.tree.leaves(jax.tree.map(np.array_equal, negated, plain)))


def test_procedure_2_freezes_the_encoder_and_procedure_3_trains_it(tiny_data):
    _, data = tiny_data
    for name in ("vae2", "vae3"):
        image_phase, action_phase = group_study.phases(name, CFG)
        _, _, after_image, _ = _train(name, data, [image_phase])
        phase_b = [action_phase._replace(select_best=None)]
        _, _, trained, _ = _train(name, data, phase_b, params=after_image)
        before, after = after_image["params"], trained["params"]
        same = jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b)), before, after)
        encoder_same = all(jax.tree.leaves(same["encoder"]))
        assert encoder_same == (name == "vae2"), name
        assert not all(jax.tree.leaves(same["action_decoder"])), name
        assert all(jax.tree.leaves(same["image_decoder"])), name  # the action phase leaves it


def test_train_epoch_is_traced_once(tiny_data):
    """Both epoch forms (the accelerator's scan, the CPU's loop over a jitted step) compile the
    step once however many epochs run."""
    _, data = tiny_data
    model = group_study.build_model("cnn", CFG, (SIZE, SIZE))
    params = group_study.init_params(model, (SIZE, SIZE), 0)
    loss = pretrain.make_loss(_batch_terms(model), {"action": 1.0}, 0.0, losses.l2_penalty)
    optimizer = pretrain.make_optimizer(params, 1e-3, None)
    for scan in (True, False):
        chex.clear_trace_counter()  # chex counts by function, and both forms share make_step's
        step = chex.assert_max_traces(pretrain.make_step(loss, optimizer), n=1)
        epoch = pretrain.make_epoch(step, scan=scan)
        state = pretrain.TrainState(
            params, optimizer.init(params), jnp.zeros((), jnp.int32), jax.random.PRNGKey(0)
        )
        rng = np.random.default_rng(0)
        for _ in range(3):
            batches = pretrain.shuffled_batches(rng, np.arange(32), 8)
            state, metrics = epoch(state, data, batches)
        assert int(state.step) == 12, scan
        assert np.isfinite(float(metrics["loss/total"])), scan


def test_a_micro_batched_step_is_the_whole_batch_step(tiny_data):
    """The CPU's slices (make_step's micro_batch) average to the whole batch's loss and gradient:
    the CNN without dropout draws no noise, so one step gives the same parameters either way."""
    _, data = tiny_data
    cfg = dataclasses.replace(CFG, cnn=dataclasses.replace(CFG.cnn, dropout=0.0))
    model = group_study.build_model("cnn", cfg, (SIZE, SIZE))
    params = group_study.init_params(model, (SIZE, SIZE), 0)
    loss = pretrain.make_loss(_batch_terms(model), {"action": 1.0}, 1e-3, losses.l2_penalty)
    optimizer = optax.sgd(0.1)  # Adam's first step is sign-like: it would hide a scaled gradient
    state = pretrain.TrainState(
        params, optimizer.init(params), jnp.zeros((), jnp.int32), jax.random.PRNGKey(0)
    )
    index = jnp.arange(8, dtype=jnp.int32)
    results = [
        jax.jit(pretrain.make_step(loss, optimizer, micro_batch=m))(state, data, index)
        for m in (0, 4, 2)
    ]
    assert [pretrain.micro_batches(8, m) for m in (0, 4, 2)] == [1, 2, 4]
    (whole, whole_metrics), *micro = results
    for stepped, metrics in micro:
        chex.assert_trees_all_close(stepped.params, whole.params, rtol=1e-5, atol=1e-6)
        chex.assert_trees_all_close(metrics, whole_metrics, rtol=1e-5)
    # Slices that do not divide the batch, or are not smaller than it, leave it whole.
    assert [pretrain.micro_batches(b, 16) for b in (32, 24, 16, 8)] == [2, 1, 1, 1]
    # On CPU the default slice shrinks from 16 to 8 samples above 32x32 pixels.
    assert [pretrain.micro_batches(32, None, image_pixels=p) for p in (32 * 32, 64 * 64)] == [2, 4]


def test_kl_warmup_ramps_the_weight_from_zero():
    """A warmed-up term weighs weight * min(1, step / steps); the others weigh their value."""
    terms = lambda params, batch, rng, train: {
        "kl": jnp.full(4, 2.0),
        "image": jnp.full(4, 3.0),
    }
    loss = pretrain.make_loss(
        terms, {"kl": 0.5, "image": 1.0}, 0.0, lambda p: jnp.zeros(()), {"kl": 10}
    )
    total = lambda step: float(loss(None, None, None, step)[0])
    assert total(jnp.int32(0)) == pytest.approx(3.0)  # KL off at the start
    assert total(jnp.int32(5)) == pytest.approx(3.0 + 0.5 * 0.5 * 2.0)
    assert total(jnp.int32(40)) == pytest.approx(4.0)  # full weight after the ramp
    assert total(None) == pytest.approx(4.0)
    warm = group_study.phases("vae2", dataclasses.replace(CFG, kl_warmup_epochs=2.5))[0]
    assert warm.name == "image" and warm.warmup_epochs == {"kl": 2.5}


def test_a_phase_l2_replaces_the_study_l2(tiny_data):
    """study.image_l2 sets the regulariser of the image phase only; fit's l2 elsewhere."""
    _, data = tiny_data
    image, action = group_study.phases("vae3", dataclasses.replace(CFG, image_l2=0.0))
    assert image.l2 == 0.0 and action.l2 is None
    phase = group_study.phases("cnn", CFG)[0]._replace(epochs=1, select_best=None)
    for l2, same in ((None, False), (0.0, True)):
        _, _, _, history = _train("cnn", data, [phase._replace(l2=l2)])
        record = history[-1]
        assert (record["train/loss/total"] == record["train/loss/action"]) == same, l2


def test_median_of_five_runs_is_the_third_best():
    rows = evaluate.score_table(
        {"perfect": np.array([10.0, 30.0, 20.0, 50.0, 40.0]), "cnn": np.array([1, 9, 3, 7, 5.0])}
    )
    assert rows[0]["median"] == 30.0 and rows[1]["median"] == 5.0
    assert rows[1]["ratio_to_perfect"] == pytest.approx(5.0 / 30.0)


def test_split_by_run_keeps_episodes_whole():
    source = np.repeat([0, 1], 50)
    run = np.tile(np.repeat(np.arange(10), 5), 2)
    train, val = group_study.split_by_run(source, run, 0.2, seed=0)
    assert len(np.intersect1d(train, val)) == 0 and len(train) + len(val) == 100
    episodes = lambda idx: set(zip(source[idx], run[idx], strict=True))
    assert not episodes(train) & episodes(val)
    assert len(episodes(val)) == 4


def test_checkpoint_round_trip_gives_identical_predictions(tiny_data, tmp_path):
    arrays, data = tiny_data
    for name in ("vae1", "cnn"):
        model, _, trained, _ = _train(name, data, group_study.phases(name, CFG)[:1])
        group_study.save_checkpoint(tmp_path / name, name, CFG, (SIZE, SIZE), trained, {})
        loaded_name, loaded_model, loaded, _ = group_study.load_checkpoint(tmp_path / name)
        assert loaded_name == name
        images = to_float_images(data["images"][:8])
        np.testing.assert_array_equal(
            group_study.predict_actions(model, trained, images),
            group_study.predict_actions(loaded_model, loaded, images),
        )
    with pytest.raises(ValueError, match="not a model checkpoint"):
        group_study.load_checkpoint(tmp_path)


def test_loading_a_checkpoint_compiles_nothing(tmp_path):
    # An eager flax init as the restore target compiled every initialiser and layer op by op,
    # (92 programs, 16.8 s for the quick VAE) in each process that loads a model. 48x48: a shape no
    # other test initialises eagerly, so such an init would compile here; jit builds the params.
    shape = (48, 48)
    model = group_study.build_model("vae1", CFG, shape)
    params = jax.jit(lambda: group_study.init_params(model, shape, 0))()
    group_study.save_checkpoint(tmp_path, "vae1", CFG, shape, params, {})
    compiled = []
    handler = logging.Handler()
    handler.emit = lambda record: compiled.append(record.getMessage())
    dispatch = logging.getLogger("jax._src.dispatch")
    dispatch.addHandler(handler)
    try:
        with jax.log_compiles(True):
            _, _, loaded, _ = group_study.load_checkpoint(tmp_path)
            during_load = [m for m in compiled if "XLA compilation" in m]
            jax.jit(lambda x: x * 3.0 + 1.0)(jnp.ones(7))  # a compile the capture must see
    finally:
        dispatch.removeHandler(handler)
    assert not during_load, during_load
    assert any("XLA compilation" in m for m in compiled), compiled
    assert _equal(loaded, params)


def test_vae2_and_vae3_share_one_image_branch_across_calls(tiny_data, tmp_path, capsys):
    arrays, _ = tiny_data
    cfg = dataclasses.replace(CFG, models=("vae2", "vae3"), epochs=1, image_epochs=1)
    # Two calls with disjoint subsets, as two processes sharing a run folder would make.
    first = group_study.train_models(arrays, cfg, tmp_path, seed=0, only=("vae2",))
    assert list(first) == ["vae2"]
    second = group_study.train_models(arrays, cfg, tmp_path, seed=0, only=("vae3",))
    assert list(second) == ["vae2", "vae3"]
    assert "reusing" in capsys.readouterr().out  # the image branch was not trained twice
    encoders = {
        name: group_study.load_checkpoint(tmp_path / name)[2]["params"]["encoder"]
        for name in ("image_branch", "vae2", "vae3")
    }
    assert _equal(encoders["vae2"], encoders["image_branch"])  # procedure 2 froze it
    assert not _equal(encoders["vae3"], encoders["image_branch"])  # procedure 3 trained it
    meta = json.loads((tmp_path / "vae3" / "model.json").read_text())
    assert meta["train_seconds"] >= meta["image_branch_seconds"] > 0
    with pytest.raises(ValueError, match="not in study.models"):
        group_study.train_models(arrays, cfg, tmp_path, seed=0, only=("cnn",))


def _equal(a, b) -> bool:
    return all(jax.tree.leaves(jax.tree.map(np.array_equal, a, b)))


def test_the_wrapped_action_loss_is_periodic_and_matches_mse_near_zero():
    behind = jnp.array([np.pi - 0.1]), jnp.array([-np.pi + 0.1])  # 0.2 rad apart, via pi
    wrapped = group_study.action_error(*behind, "wrapped")
    np.testing.assert_allclose(wrapped, 2 * (1 - np.cos(0.2)), rtol=1e-5)
    np.testing.assert_allclose(group_study.action_error(*behind), (2 * np.pi - 0.2) ** 2, rtol=1e-5)
    small = jnp.array([0.01]), jnp.array([0.0])
    np.testing.assert_allclose(group_study.action_error(*small, "wrapped"), 1e-4, rtol=1e-3)
    with pytest.raises(ValueError, match="action_loss"):
        dataclasses.replace(CFG, action_loss="l1").validate()


def test_the_vector_action_head_decodes_its_direction_and_trains_on_the_unit_vector():
    cfg = group_study.StudyConfig(vae=VAEConfig(action_head="vector"), action_loss="wrapped")
    model = group_study.build_model("vae1", cfg, (SIZE, SIZE))
    params = group_study.init_params(model, (SIZE, SIZE), seed=0)
    # A head that ignores z and points at 3 rad with length 1: the decoded action is 3, and
    # for a target 0.2 rad away across the +-pi seam both terms are 2 (1 - cos(0.2)):
    # the training term is the squared distance to the target's unit vector.
    head = params["params"]["action_decoder"]
    angle = 3.0
    head = {
        "kernel": jnp.zeros_like(head["kernel"]),
        "bias": jnp.array([np.cos(angle), np.sin(angle)]),
    }
    params = {"params": dict(params["params"], action_decoder=head)}
    images = jnp.zeros((2, SIZE, SIZE, 3))
    np.testing.assert_allclose(
        group_study.predict_actions(model, params, images, "wrapped"), angle, rtol=1e-6
    )
    targets = jnp.array([angle, angle + 0.2 - 2 * np.pi])
    terms = group_study.terms_fn(model, "wrapped")(
        params, images, targets, jax.random.PRNGKey(0), False
    )
    np.testing.assert_allclose(terms["action"], [0.0, 2 * (1 - np.cos(0.2))], atol=1e-6)
    np.testing.assert_allclose(terms["angle"], terms["action"], atol=1e-6)
    # Half the length: the angle's error is unchanged, the distance to the unit vector is not.
    params["params"]["action_decoder"]["bias"] = head["bias"] / 2
    terms = group_study.terms_fn(model, "wrapped")(
        params, images, targets, jax.random.PRNGKey(0), False
    )
    np.testing.assert_allclose(terms["action"][0], 0.25, rtol=1e-5)
    np.testing.assert_allclose(terms["angle"][0], 0.0, atol=1e-6)
    with pytest.raises(ValueError, match="action_head"):
        dataclasses.replace(cfg, action_loss="mse").validate()


def test_vae_validation_terms_decode_the_mean_latent(tiny_data):
    """Validation scores what the policy reads (the mean of q(z|x)), whatever the rng."""
    _, data = tiny_data
    model = group_study.build_model("vae1", CFG, (SIZE, SIZE))
    params = group_study.init_params(model, (SIZE, SIZE), 0)
    images, targets = jnp.asarray(data["images"][:4]), jnp.asarray(data["targets"][:4])
    terms_of = group_study.terms_fn(model)
    terms = terms_of(params, images, targets, jax.random.PRNGKey(0), False)
    again = terms_of(params, images, targets, jax.random.PRNGKey(1), False)
    for key in terms:
        np.testing.assert_array_equal(terms[key], again[key])
    mean = model.apply(params, images, method=VAE.encode)
    decoded, action = model.apply(params, mean, method=VAE.decode)
    np.testing.assert_allclose(
        terms["image"], jnp.mean(jnp.square(decoded - images), axis=(1, 2, 3)), rtol=1e-5
    )
    np.testing.assert_allclose(terms["action"], jnp.square(action - targets), rtol=1e-5)
    sampled = terms_of(params, images, targets, jax.random.PRNGKey(0), True)
    assert not np.allclose(sampled["image"], terms["image"])


def test_validation_is_the_same_as_a_scan_and_as_a_loop(tiny_data):
    _, data = tiny_data
    model = group_study.build_model("vae1", CFG, (SIZE, SIZE))
    params = group_study.init_params(model, (SIZE, SIZE), 0)
    batches, mask = pretrain.padded_batches(np.arange(20), 8)  # 3 batches, the last padded
    results = [
        pretrain.make_validate(_batch_terms(model), scan=scan)(params, data, batches, mask)
        for scan in (True, False)
    ]
    for key in results[0]:
        np.testing.assert_allclose(results[0][key], results[1][key], rtol=1e-5)


def test_dihedral_augmentation_is_exact_for_the_centred_view(group_env):
    """Each output is one of the 8 symmetries of its input, the label negated exactly when the
    symmetry mirrors; and the renderer agrees: the scene mirrored about the view's centre line
    (x -> -x, every angle a -> pi - a, so the heading error d -> -d) renders the mirrored image."""
    from mvt_jax import augment

    images = jnp.arange(8 * 4 * 4 * 1, dtype=jnp.float32).reshape(8, 4, 4, 1)
    angles = jnp.linspace(-1.0, 1.0, 8)
    out, labels = augment.dihedral(images, angles, jax.random.PRNGKey(0))
    kinds = set()
    for i in range(8):
        turns = [jnp.rot90(images[i], k) for k in range(4)]
        if any(bool(jnp.array_equal(out[i], t)) for t in turns):
            assert labels[i] == angles[i]
            kinds.add("turn")
        else:
            assert any(bool(jnp.array_equal(out[i], t[:, ::-1])) for t in turns)
            assert labels[i] == -angles[i]
            kinds.add("mirror")
    assert kinds == {"turn", "mirror"}
    # study.augment=dihedral hands pretrain.fit the same transform on its image batches.
    batch = group_study.dihedral_batch({"images": images, "targets": angles}, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(batch["images"], out)
    np.testing.assert_array_equal(batch["targets"], labels)

    world = jax.jit(group_env.reset)(jax.random.PRNGKey(4)).pipeline_state
    data, talk = world.data, world.conversation
    mirrored = world.replace(
        data=data.replace(
            qpos=data.qpos.at[0].multiply(-1.0).at[2].set(jnp.pi - data.qpos[2]),
            mocap_pos=data.mocap_pos.at[:, 0].multiply(-1.0),
        ),
        conversation=talk.replace(
            gaze=jnp.pi - talk.gaze, saliency_point=talk.saliency_point.at[0].multiply(-1.0)
        ),
    )
    image, image_mirrored = group_env.render(world), group_env.render(mirrored)
    np.testing.assert_allclose(image_mirrored, image[:, ::-1], atol=2e-3)
    error = group_env.privileged_state(world)[0]
    np.testing.assert_allclose(group_env.privileged_state(mirrored)[0], -error, atol=1e-5)


def test_the_log_variance_bias_starts_where_the_config_puts_it():
    cfg = group_study.StudyConfig(vae=VAEConfig(log_var_bias_init=-6.0))
    model = group_study.build_model("vae1", cfg, (32, 32))
    params = group_study.init_params(model, (32, 32), seed=0)
    bias = params["params"]["encoder"]["log_var"]["bias"]
    np.testing.assert_array_equal(bias, np.full(cfg.vae.latent_dim, -6.0, np.float32))
    default = group_study.init_params(
        group_study.build_model("vae1", group_study.StudyConfig(), (32, 32)), (32, 32), seed=0
    )
    np.testing.assert_array_equal(default["params"]["encoder"]["log_var"]["bias"], 0.0)


def test_the_latent_traversal_walks_each_dimension_around_the_data_mean():
    """Row d sweeps z_d over mean +- 2 sd of the latents; the other dimensions stay at the mean."""
    latents = np.array([[0.0, 10.0], [2.0, 14.0]])  # mean (1, 12), sd (1, 2)
    grid, offsets = group_figures.traversal_grid(latents, sds=2.0, steps=5)
    np.testing.assert_allclose(offsets, [-2, -1, 0, 1, 2])
    assert grid.shape == (2, 5, 2)
    np.testing.assert_allclose(grid[0, :, 0], [-1, 0, 1, 2, 3])
    np.testing.assert_allclose(grid[0, :, 1], 12)
    np.testing.assert_allclose(grid[1, :, 1], [8, 10, 12, 14, 16])
    np.testing.assert_allclose(grid[1, :, 0], 1)


@pytest.mark.parametrize("killed_at", ["history.json", "model.json"])
def test_a_crash_before_the_checkpoint_is_complete_leaves_the_model_to_train_again(
    tiny_data, tmp_path, monkeypatch, killed_at
):
    """The finished marker (files.mark_finished) is written last, after the loss history and
    model.json: a run killed while it writes either must train that model again, not count it
    done without them (the loss figures and a resumed vae2/vae3 read the history,
    load_checkpoint model.json)."""
    arrays, _ = tiny_data
    cfg = dataclasses.replace(CFG, models=("cnn",), epochs=1)
    write_json = files.write_json

    def killed_while_writing(path, value, indent=2):
        if Path(path).name == killed_at:
            raise KeyboardInterrupt
        write_json(path, value, indent)

    monkeypatch.setattr(files, "write_json", killed_while_writing)
    with pytest.raises(KeyboardInterrupt):
        group_study.train_models(arrays, cfg, tmp_path, seed=0)
    assert not files.is_finished(tmp_path / "cnn")
    assert group_study.existing_checkpoints(tmp_path, cfg.models) == {}
    monkeypatch.undo()
    assert list(group_study.train_models(arrays, cfg, tmp_path, seed=0)) == ["cnn"]
    assert files.is_finished(tmp_path / "cnn")
    assert json.loads((tmp_path / "cnn" / "history.json").read_text())[0]["epoch"] >= 0
    assert json.loads((tmp_path / "cnn" / "model.json").read_text())["model"] == "cnn"


def test_a_fit_killed_between_epochs_resumes_to_the_params_of_one_never_killed(tiny_data, tmp_path):
    """vae2's two phases (the second with a frozen encoder's optimizer), killed in the first
    phase, resumed, killed in the second, resumed: the same params and history as one fit."""
    _, data = tiny_data

    def fit(checkpoint=None, log=lambda record: None):  # vae2's 2 + 3 epochs
        return _train("vae2", data, checkpoint=checkpoint, log=log)[2:]

    expected, expected_history = fit()
    path = tmp_path / epoch_checkpoint.NAME
    # Killed in the log of that call's 2nd epoch (phase 0 epoch 1: the save holds epoch 0), then
    # of its 3rd (phase 1 epoch 1: the save holds phase 0 and phase 1's epoch 0).
    for kill_at, held in ((2, 1), (3, 3)):
        records = []

        def log(record, kill_at=kill_at, records=records):
            records.append(record)
            if len(records) == kill_at:
                raise KeyboardInterrupt

        with pytest.raises(KeyboardInterrupt):
            fit(EpochCheckpoint(path, every_s=0.0), log)
        saved = EpochCheckpoint(path).load(np.random.default_rng())[0]
        assert len(saved["history"]) == held
    checkpoint = EpochCheckpoint(path, every_s=0.0)
    trained, history = fit(checkpoint)
    assert _equal(trained, expected)
    timing = ("seconds", "samples_per_s")
    assert [{k: v for k, v in r.items() if k not in timing} for r in history] == [
        {k: v for k, v in r.items() if k not in timing} for r in expected_history
    ]
    assert checkpoint.elapsed() > checkpoint.earlier_seconds > 0
