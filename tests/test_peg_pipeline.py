"""`train.py --config.task=peg` end to end on the cpu-smoke preset, resuming, shards, eval.py."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import eval as eval_cli
import train as train_cli
from envs.peg_insertion import PegInsertion
from mvt_jax import config as config_lib
from mvt_jax import peg_pipeline, pipeline
from mvt_jax import peg_representation as rep
from mvt_jax.data import peg as peg_data
from mvt_jax.models.multimodal import MultimodalModel
from mvt_jax.policy import ppo


@pytest.fixture(scope="module")
def peg_run(tmp_path_factory):
    """One cpu-smoke peg run: its folder and the printed output."""
    run = tmp_path_factory.mktemp("peg") / "run"
    argv = ["--preset", "cpu-smoke", "--config.task=peg", f"--config.run_dir={run}"]
    assert train_cli.main(argv) == 0
    return run, argv


def test_train_writes_a_complete_peg_run_folder(peg_run):
    run, _ = peg_run
    for name in (
        "config.json",
        "metrics.jsonl",
        "report.md",
        "data/peg/shard-00000.npz",
        "data/peg/shard-00001.json",
        peg_pipeline.DATASET_SUMMARY,
        "representations/full/model.json",
        "representations/full/finished.json",
        "figures/full.png",
        "ppo/ppo-latent-full/policy/policy.json",
        "eval.json",
        "figures/insertion_success.png",
    ):
        assert (run / name).exists(), name
    rows = {r["policy"]: r for r in json.loads((run / "eval.json").read_text())["rows"]}
    assert set(rows) == {"heuristic", "random", "ppo-latent-full"}
    steps = pipeline.load_run(run)[0].eval.steps
    for row in rows.values():
        assert 0.0 <= row["success_at_end"] <= row["ever_inserted"] <= 1.0
        curve = row["inserted_by_step"]  # what figures/insertion_success.png draws
        assert len(curve) == steps and curve[-1] == pytest.approx(row["success_at_end"])
        assert max(curve) <= row["ever_inserted"]
    report = (run / "report.md").read_text()
    assert "| full |" in report and "| ppo-latent-full |" in report
    drawn = [f"figures/{path.name}" for path in (run / "figures").glob("*.png")]
    assert len(drawn) == 3 and all(f"]({name})" in report for name in drawn), drawn
    stages = {json.loads(line).get("stage") for line in open(run / "metrics.jsonl")}
    assert {"collect", "ppo", "eval"} <= stages


def test_a_second_run_on_the_folder_reuses_every_stage(peg_run, capsys):
    run, argv = peg_run
    capsys.readouterr()
    assert train_cli.main(argv) == 0
    out = capsys.readouterr().out
    for line in (
        "[collect] skipped: every representation is trained",
        "[pretrain] reusing",
        "[ppo] reusing",
        "[eval] reusing",
    ):
        assert line in out
    assert (run / peg_pipeline.DATASET_SUMMARY).read_text() in out  # the first run's summary


def test_a_run_resumes_without_its_dataset_once_the_representations_are_trained(
    peg_run, tmp_path, capsys
):
    """The shards are not read again (nor needed) after pretraining; without the saved summary
    (a folder from before it was saved) the dataset is collected again, as before."""
    run, _ = peg_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("data"))
    (copy / "report.md").unlink()
    argv = ["--preset", "cpu-smoke", "--config.task=peg", f"--config.run_dir={copy}"]
    capsys.readouterr()
    assert train_cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "[collect] skipped" in out and "[eval] reusing" in out
    assert not (copy / "data").exists()
    assert "| ppo-latent-full |" in (copy / "report.md").read_text()
    (copy / peg_pipeline.DATASET_SUMMARY).unlink()
    assert train_cli.main(argv) == 0
    assert "[collect] skipped" not in capsys.readouterr().out
    assert (copy / "data" / "peg" / "shard-00001.npz").exists()
    assert (copy / peg_pipeline.DATASET_SUMMARY).read_text() == (
        run / peg_pipeline.DATASET_SUMMARY
    ).read_text()


def test_an_interrupted_collection_resumes_at_its_missing_shard(peg_run, tmp_path):
    """A lost shard is collected again, bit for bit; the others are read back."""
    run, _ = peg_run
    cfg = pipeline.load_run(run)[0]
    shards = run / "data" / "peg"
    kept = tmp_path / "shards"
    kept.mkdir()
    for path in shards.glob("shard-00000.*"):
        (kept / path.name).write_bytes(path.read_bytes())
    env = PegInsertion(cfg.env)
    resumed = peg_data.collect(env, cfg.data, cfg.seed, progress=False, shard_folder=kept)
    full = peg_data.collect(env, cfg.data, cfg.seed, progress=False, shard_folder=shards)
    assert (kept / "shard-00001.npz").exists()
    for key in ("rgb", "depth", "ft", "flow", "action", "unpaired_index", "val_index"):
        np.testing.assert_array_equal(resumed[key], full[key], err_msg=key)


def test_the_peg_latent_is_the_frozen_representation_of_the_observation(peg_run):
    run, _ = peg_run
    checkpoint = run / "representations" / "full"
    encode, latent = peg_pipeline.frozen_encoder(checkpoint)
    model, params, _ = rep.load_representation(checkpoint)
    cfg = pipeline.load_run(run)[0]
    obs = jax.jit(PegInsertion(cfg.env).reset)(jax.random.PRNGKey(1)).obs
    z = jax.jit(encode)(obs)
    assert z.shape == (latent,)
    batch = {
        "rgb": jnp.round(obs["pixels/rgb"] * 255.0)[None] / 255.0,
        "depth": obs["pixels/depth"][None],
        "ft": obs["ft"][None],
        "proprio": obs["proprio"][None],
    }
    expected = model.apply({"params": params}, batch, None, method=MultimodalModel.encode)[1][0]
    np.testing.assert_allclose(z, expected, rtol=1e-5, atol=1e-6)
    grad = jax.grad(lambda rgb: jnp.sum(encode({**obs, "pixels/rgb": rgb})))(obs["pixels/rgb"])
    assert np.all(np.isfinite(grad))


def test_privileged_ppo_trains_in_an_env_that_renders_nothing():
    cfg = pipeline.make_config("cpu-smoke", ["task=peg"])
    env = peg_pipeline.policy_env(cfg, "ppo-privileged", {})
    obs = jax.eval_shape(env.env.reset, jax.random.PRNGKey(0)).obs
    assert not any(k.startswith("pixels/") for k in obs)
    assert env.observation_size == {"state": obs["privileged_state"].shape}


def test_eval_scores_a_peg_run_and_writes_a_gif(peg_run, capsys):
    run, _ = peg_run
    assert eval_cli.main([str(run), "--runs", "2", "--steps", "10", "--gif-steps", "3"]) == 0
    out = capsys.readouterr().out
    assert "heuristic" in out and "ppo-latent-full" in out and "Insertion success" in out
    assert (run / "figures" / "rollout-ppo-latent-full.gif").exists()
    assert "(figures/rollout-ppo-latent-full.gif)" in (run / "report.md").read_text()


@pytest.mark.parametrize(
    "override, message",
    [
        ("env.image_size=32", "image_size must be 64 or 128"),
        ("representations=full,no_touch", "unknown"),
        ("policies=pixels", "the peg task has"),
        ("representation.model.image_size=128", "must match"),
        ("representation.seed=3", "set --config.seed instead"),
        ("privileged_num_minibatches=-1", "must be >= 0"),
    ],
)
def test_bad_peg_configs_are_refused_before_anything_runs(override, message):
    with pytest.raises(ValueError, match=message):
        pipeline.make_config("cpu-smoke", ["task=peg", override])


def test_the_cli_refuses_group_only_options_for_peg(capsys):
    assert train_cli.main(["--config.task=peg", "--models", "vae1"]) == 2
    assert "peg task has none" in capsys.readouterr().err
    assert train_cli.main(["--config.task=walk"]) == 2
    assert "task must be one of" in capsys.readouterr().err


def test_only_the_privileged_policy_takes_privileged_num_minibatches():
    cfg = pipeline.make_config("gpu", ["task=peg", "representations=full,no_vision"])
    configs = {n: peg_pipeline.policy_ppo_config(cfg, n) for n in peg_pipeline.policy_names(cfg)}
    assert {n: (c.observation, c.num_minibatches) for n, c in configs.items()} == {
        "ppo-latent-full": ("latent", 8),
        "ppo-latent-no_vision": ("latent", 8),
        "ppo-privileged": ("privileged", 64),
    }
    unset = pipeline.make_config("quick", ["task=peg"])
    assert peg_pipeline.policy_ppo_config(unset, "ppo-privileged").num_minibatches == 4
    # Its batch must tile the envs too, checked before anything runs.
    with pytest.raises(ValueError, match="ppo.num_envs .* privileged_num_minibatches=3"):
        pipeline.make_config(
            "cpu-smoke", ["task=peg", "policies=latent,privileged", "ppo.num_envs=8",
                          "privileged_num_minibatches=3"]
        )  # fmt: skip


def test_every_peg_preset_is_valid():
    for name in peg_pipeline.PRESETS:
        cfg = pipeline.make_config(name, ["task=peg"])
        assert cfg.preset == name and cfg.task == "peg"


def test_the_ablations_change_only_what_they_name():
    cfg = pipeline.make_config("cpu-smoke", ["task=peg"])
    full = peg_pipeline.representation_config(cfg, "full")
    expected = {
        "no_haptics": {"model.modalities": ("rgb", "depth", "proprio")},
        "no_vision": {"model.modalities": ("ft", "proprio")},
        "deterministic": {"model.fusion": "deterministic"},
        "no_pairing": {"weights.paired": 0.0, "weights.unpaired": 0.0},
        "reconstruction": {"model.objective": "reconstruction"},
        "scene_depth": {"model.scene_depth_size": 32},
        "insertion": {"model.insertion_head": True},
        "reward": {"model.reward_head": True},
        "episode_contrast": {"model.episode_contrast": True},
    }
    assert (
        set(expected) | {"full"} == set(peg_pipeline.ABLATIONS) == set(peg_pipeline.PAPER_SUCCESS)
    )
    flat_full = config_lib.to_dict(full)
    for name, changes in expected.items():
        flat = config_lib.to_dict(peg_pipeline.representation_config(cfg, name))
        differing = {
            f"{group}.{key}"
            for group in ("model", "weights")
            for key in flat[group]
            if flat[group][key] != flat_full[group][key]
        }
        assert differing == set(changes), name
        for dotted, value in changes.items():
            group, key = dotted.split(".")
            assert flat[group][key] == (list(value) if isinstance(value, tuple) else value)


# The ids are not the bare preset names: a test keyword "gpu" marks a GPU-only test (conftest).
@pytest.mark.parametrize("preset", list(peg_pipeline.PRESETS), ids=lambda p: f"preset-{p}")
def test_every_ablation_is_a_valid_model_in_every_preset(preset):
    # e.g. the gpu preset's pairing head reads the experts' disagreement, which the
    # deterministic ablation (no experts) must drop.
    cfg = pipeline.make_config(preset, ["task=peg"])
    for name in peg_pipeline.ABLATIONS:
        peg_pipeline.representation_config(cfg, name).validate()


def test_the_report_shows_reconstruction_errors_and_the_paper_beside_each_policy():
    blank = dict.fromkeys(
        ("contact_auroc", "pairing_accuracy", "ee_mse", "flow_epe", "flow_epe_zero_baseline")
    )
    rep_rows = [
        {
            "representation": "full",
            "best_epoch": 3,
            **blank,
            "contact_auroc": 0.9,
            "contact_auroc_ft_peak": 0.954,
            "train_seconds": 10.0,
            **{
                f"probe/hole_offset_mm/{k}": v
                for k, v in zip(rep.PROBE_COLUMNS, (7.84, 10.0, 1.66, 9.5), strict=True)
            },
        },
        {
            "representation": "reconstruction",
            "best_epoch": 1,
            **blank,
            "recon_rgb_mse": 0.0123,
            "recon_ft_mse": 0.5,
            "train_seconds": 5.0,
        },
    ]
    rate = {"success_at_end": 0.5, "ever_inserted": 0.75, "median_first_success_step": 12.0}
    rows = [{"policy": p, **rate} for p in ("heuristic", "ppo-latent-reconstruction")]
    text = peg_pipeline.markdown_tables(rep_rows, rows, peg_pipeline.PegEvalConfig())
    assert "| full | 3 | 0.900 (0.954) | - | - | - | - | 7.8 / 10.0 / 1.7 / 9.5 | - | 10 |" in text
    assert "| reconstruction | 1 | - | - | - | - | - | - | rgb 0.0123, ft 0.5000 | 5 |" in text
    assert "| heuristic | 50.0% | 75.0% | 12 | - |" in text
    assert "| ppo-latent-reconstruction | 50.0% | 75.0% | 12 | 36% (T-RO) |" in text


def test_every_checkpoint_of_a_run_is_scored(peg_run, tmp_path, monkeypatch):
    """benchmarks/peg_checkpoint_success.py scores each saved PPO checkpoint beside the
    heuristic (CPU-sized: it must run, its rates must be rates)."""
    run, _ = peg_run
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import peg_checkpoint_success

    out = tmp_path / "checkpoints.json"
    argv = [str(run), "--episodes", "2", "--steps", "5", "--json", str(out)]
    assert peg_checkpoint_success.main(argv) == 0
    rows = json.loads(out.read_text())["rows"]
    steps = [s for s, _ in ppo.checkpoints(run / "ppo" / "ppo-latent-full")]
    assert steps and [r["checkpoint_step"] for r in rows] == [None, *steps]
    assert all(0.0 <= r["success_at_end"] <= r["ever_inserted"] <= 1.0 for r in rows)


def test_a_checkpoint_loads_without_the_finished_policy_folder(peg_run):
    """A run stopped before PPO saved policy/ (killed at a time limit, say) still has its
    checkpoints: rebuilt from the run's config, each acts exactly as through the saved folder."""
    run, _ = peg_run
    cfg, representations, policies = peg_pipeline.load_run(run)
    name = "ppo-latent-full"
    env = peg_pipeline.policy_env(cfg, name, representations)
    _, path = ppo.checkpoints(run / "ppo" / name)[-1]
    saved, saved_params = ppo.load_policy(policies[name], checkpoint=path)
    rebuilt, params = ppo.load_checkpoint_policy(
        path, peg_pipeline.policy_ppo_config(cfg, name), env
    )
    for a, b in zip(jax.tree.leaves(saved_params), jax.tree.leaves(params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    rng = np.random.default_rng(0)
    obs = {
        k: jnp.asarray(rng.normal(size=(3, *shape)), jnp.float32)
        for k, shape in env.observation_size.items()
    }
    key = jax.random.PRNGKey(0)
    np.testing.assert_array_equal(np.asarray(saved(obs, key)), np.asarray(rebuilt(obs, key)))


def test_preset_wall_time_reads_a_runs_stage_times_and_scores(peg_run, monkeypatch):
    """benchmarks/preset_wall_time.py's read-out of a finished run (the runs themselves are
    whole train.py processes: too slow for the suite)."""
    run, _ = peg_run
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    import preset_wall_time

    seconds = preset_wall_time.stage_seconds(run)
    assert {"seconds/collect", "seconds/pretrain", "seconds/ppo", "seconds/total"} <= set(seconds)
    assert seconds["seconds/total"] >= seconds["seconds/ppo"] > 0
    evaluated = {
        r["policy"]: r["success_at_end"]
        for r in json.loads((run / "eval.json").read_text())["rows"]
    }
    assert preset_wall_time.scores(run) == {f"score/{k}": v for k, v in evaluated.items()}
