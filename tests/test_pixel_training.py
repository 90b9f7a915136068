"""Training from the cameras (``obs=pixels``): what a pixel policy and critic read, the
training envs of every task, every recipe end to end, seeded determinism, the
observation facts of datasets and bases, and the default encoder's cache."""

from __future__ import annotations

import csv
import dataclasses
import functools

import pytest
import torch
from torchrl.envs import CatTensors, Compose, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from reshil import cli, demos, keys, recipes, task_tools, tasks
from reshil.base_policy import ZeroBasePolicy
from reshil.config import TrainConfig
from reshil.encoder import EncodeImages, feature_key
from reshil.settings import EncoderConfig
from reshil.transforms import ResidualActionTransform
from reshil_recipes import common

from conftest import TASKS, TINY_IMAGE

PROPRIOCEPTION = ["tcp_pose", "wrench", "ur5/joint_pos", "ur5/joint_vel"]


def privileged_keys(task: str) -> set[str]:
    """What the state mode observes beyond proprioception: the task's state estimates,
    which only the simulator (or a perception system) knows."""
    state = tasks.observation_keys(tasks.load(task))
    return set(state) - set(PROPRIOCEPTION)


def flat_transforms(env) -> list:
    """Every transform of a TransformedEnv, nested ``Compose``s opened."""
    def walk(transform):
        if isinstance(transform, Compose):
            return [leaf for sub in transform for leaf in walk(sub)]
        return [transform]

    return walk(env.transform) if isinstance(env, TransformedEnv) else []


def observation_sources(env) -> list[str]:
    """The raw env entries that ``"observation"`` is built from: each ``CatTensors``
    input traced back (a batched env concatenates its sub-envs' proprioception with the
    features), each camera feature back to its camera."""
    transforms = flat_transforms(env)
    if isinstance(env.base_env, SerialEnv):
        transforms += flat_transforms(tasks._sub_envs(env)[0])
    made = {}
    for transform in transforms:
        if isinstance(transform, CatTensors):
            assert transform.out_keys[0] not in made
            made[transform.out_keys[0]] = list(transform.in_keys)
        if isinstance(transform, EncodeImages):
            made.update({out: [camera] for camera, out in
                         zip(transform.in_keys, transform.out_keys)})

    def sources(key):
        return [leaf for part in made[key] for leaf in sources(part)] if key in made else [key]

    return sources(keys.OBSERVATION)


@pytest.mark.parametrize("recipe", ["res_hil", "hil_serl", "resfit", "act"])
def test_no_privileged_key_reaches_a_pixel_policy_or_critic(tiny_pixels, recipe):
    config = TrainConfig.from_overrides([*tiny_pixels, "base.n_demos=2"])
    if recipe == "resfit":  # its preset asks for 100 demos; keep the tiny base's 2
        config = dataclasses.replace(config, base=dataclasses.replace(config.base, n_demos=2))
    setup = recipes.resolve(recipe)[0].build(config, progress=False)
    readers = {"actor": setup.actor}
    if setup.learner is not None:
        readers["critic"] = setup.learner.loss.qvalue_network
    for env in filter(None, (setup.env, setup.eval_env)):
        residual = [t for t in flat_transforms(env) if isinstance(t, ResidualActionTransform)]
        readers["base"] = residual[0].base_policy
    for name, module in readers.items():  # a_base is the base's, from the observation
        assert set(module.in_keys) <= {keys.OBSERVATION, keys.ACTION, keys.ACTION_BASE,
                                       keys.ENV_INDEX}, name
    cameras = list(tasks.first_composer_env(setup.eval_env).task.cameras)
    for env in filter(None, (setup.env, setup.eval_env)):
        sources = observation_sources(env)
        assert sources == [*PROPRIOCEPTION, *cameras]
        assert not set(sources) & privileged_keys("peg_in_hole_easy")


@pytest.mark.parametrize("task", TASKS)
def test_pixel_training_envs_hold_their_specs_and_read_no_task_state(task, tiny_encoder):
    config = TrainConfig.from_overrides([f"task={task}", "obs=pixels",
                                         f"image_size={TINY_IMAGE}",
                                         f"encoder.weights={tiny_encoder}",
                                         "evaluation.batch=2", "evaluation.episodes=2"])
    env = common.CollectionEnv(config, functools.partial(ZeroBasePolicy, 6))()
    check_env_specs(env)
    eval_env = common.evaluation_env(config, functools.partial(ZeroBasePolicy, 6))
    check_env_specs(eval_env)
    raw = tasks.composer_env_of(env)
    for built in (env, eval_env):
        sources = observation_sources(built)
        assert sources == [*PROPRIOCEPTION, *raw.task.cameras]
        assert not set(sources) & privileged_keys(task)
    width = 24 + 512 * len(raw.task.cameras)
    assert env.observation_spec[keys.OBSERVATION].shape == (width,)
    assert eval_env.observation_spec[keys.OBSERVATION].shape == (2, width)
    assert not any(key in env.observation_spec.keys() for key in raw.task.cameras)


def _metrics(run_dir):
    with (run_dir / "metrics.csv").open() as handle:
        return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(handle)]


def _train(capsys, *argv):
    code = cli.main(["train", *argv, "--quiet"])
    out = capsys.readouterr()
    assert code == 0, out.err
    return out


def test_same_seed_pixel_runs_give_identical_metrics(tiny_pixels, tmp_path, capsys):
    for name in ("a", "b"):
        _train(capsys, "res_hil", *tiny_pixels, "budget_transitions_override=30",
               "--out", str(tmp_path / name))
    first, second = _metrics(tmp_path / "a"), _metrics(tmp_path / "b")
    assert first == second and len(first) == 2
    assert float(first[-1]["intervention_ratio_window"]) >= 0


@pytest.mark.parametrize("recipe", ["hil_serl", "resfit", "naive_res_hil", "act"])
def test_every_recipe_trains_from_pixels(tiny_pixels, tmp_path, capsys, recipe):
    extra = ["base.n_demos=2"] if recipe == "resfit" else []
    _train(capsys, recipe, *tiny_pixels, *extra, "--out", str(tmp_path / recipe))
    rows = _metrics(tmp_path / recipe)
    assert [int(r["transitions"]) for r in rows] == [0, 30, 60]


def test_a_state_dataset_or_base_is_refused_by_a_pixel_run(tiny, tiny_pixels, tmp_path):
    state_base = next(item for item in tiny if item.startswith("base.checkpoint="))
    pixel = [item for item in tiny_pixels if not item.startswith("base.checkpoint=")]
    with pytest.raises(ValueError, match="holds state observations, the run needs pixels"):
        recipes.resolve("res_hil")[0].build(
            TrainConfig.from_overrides([*pixel, state_base]), progress=False)
    own = tmp_path / "own"
    demos.collect("peg_in_hole_easy", episodes=1, seed=5, out=own)
    with pytest.raises(ValueError, match="holds state observations, the run needs pixels"):
        recipes.resolve("hil_serl")[0].build(
            TrainConfig.from_overrides([*tiny_pixels, f"base.demos={own}"]), progress=False)


def test_a_pixel_dataset_records_its_observations(tiny_pixels):
    config = TrainConfig.from_overrides(tiny_pixels)
    dataset = common.demo_dataset(config, progress=False)
    data, metadata = demos.load_dataset(dataset)
    fingerprint = common.load_encoder(common.encoder_file(config)).fingerprint()
    assert metadata["schema"] == demos.SCHEMA
    assert metadata["observation"] == {"obs": "pixels", "image_size": TINY_IMAGE,
                                       "encoder": fingerprint}
    assert metadata["observation_keys"] == [*PROPRIOCEPTION, feature_key("wrist_left"),
                                            feature_key("wrist_right")]
    assert data[keys.OBSERVATION].shape[-1] == 24 + 2 * 512


def test_a_schema_1_dataset_reads_as_state_observations(tmp_path):
    import json

    path, _ = demos.collect("peg_in_hole_easy", episodes=1, seed=0, out=tmp_path / "old")
    meta = json.loads((path / "metadata.json").read_text())
    meta["schema"] = 1
    del meta["observation"]
    (path / "metadata.json").write_text(json.dumps(meta))
    _, metadata = demos.load_dataset(path)
    demos.check_observation(metadata, {"obs": "state"}, path)
    with pytest.raises(ValueError, match="holds state observations"):
        demos.check_observation(metadata, demos.observation_facts("pixels", 84, "abc"), path)


TINY_ENCODER = EncoderConfig(episodes_per_task=1, snapshots=1, iterations=1, batch_size=2,
                             threads=1)


def test_the_default_encoder_is_made_once_and_its_cell_names_its_recipe(tmp_path):
    settings = dataclasses.replace(TINY_ENCODER, cache=str(tmp_path))
    path = task_tools.default_encoder(settings, 16, progress=False)
    made = path.stat().st_mtime_ns
    assert task_tools.default_encoder(settings, 16, progress=False) == path
    assert path.stat().st_mtime_ns == made  # cached, not made again
    from reshil import files

    facts = files.load_weights(path)
    assert facts["recipe"]["tasks"] == tasks.task_names() and facts["pairs"] == 11
    assert common.load_encoder(path).fingerprint() == facts["fingerprint"]


@pytest.mark.parametrize("change", [
    {"episodes_per_task": 2}, {"snapshots": 2}, {"iterations": 2}, {"batch_size": 3},
    {"lr": 2e-3}, {"temperature": 0.2}, {"threads": 2}, {"seed": 1}, {"image_size": 24},
])
def test_everything_that_changes_the_default_encoder_is_in_its_cache_key(tmp_path, monkeypatch,
                                                                         change):
    made = []
    monkeypatch.setattr(task_tools, "_make_default_encoder",
                        lambda path, *args, **kwargs: made.append(path) or path)
    size = change.pop("image_size", 16)
    settings = dataclasses.replace(TINY_ENCODER, cache=str(tmp_path))
    first = task_tools.default_encoder(settings, 16, progress=False)
    second = task_tools.default_encoder(dataclasses.replace(settings, **change), size,
                                    progress=False)
    assert first != second and made == [first, second]
    # what does not change the weights leaves the cell: where the weights file would be
    names = {f.name for f in dataclasses.fields(EncoderConfig)} - {"weights", "cache"}
    assert names == {"episodes_per_task", "snapshots", "iterations", "batch_size", "lr",
                     "temperature", "threads", "seed"}


def test_the_cpu_s_instruction_sets_are_in_the_default_encoder_s_cache_key(tmp_path,
                                                                          monkeypatch):
    import reshil

    made = []
    monkeypatch.setattr(task_tools, "_make_default_encoder",
                        lambda path, *args, **kwargs: made.append(path) or path)
    settings = dataclasses.replace(TINY_ENCODER, cache=str(tmp_path))
    here = task_tools.default_encoder(settings, 16, progress=False)
    monkeypatch.setattr(reshil, "cpu_features", lambda: {"capability": "NOT_THIS_ONE",
                                                         "extensions": [], "overrides": {}})
    elsewhere = task_tools.default_encoder(settings, 16, progress=False)
    assert here != elsewhere and made == [here, elsewhere]


def test_cpu_features_name_the_kernel_overrides_that_are_set(monkeypatch):
    import reshil

    for name in reshil.KERNEL_OVERRIDES:
        monkeypatch.delenv(name, raising=False)
    plain = reshil.cpu_features()
    assert plain["capability"] == torch.backends.cpu.get_cpu_capability()
    assert plain["overrides"] == {} and set(plain["extensions"]) <= {
        "avx2", "avx512", "avx512_bf16", "vnni", "amx_tile", "amx_fp16"}
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    assert reshil.cpu_features()["overrides"] == {"ONEDNN_MAX_CPU_ISA": "AVX2"}
    assert reshil.provenance()["machine"]["cpu_features"] == reshil.cpu_features()


def test_a_pixel_run_folder_keeps_its_encoder_and_evaluates_from_it(tiny_pixels, tmp_path,
                                                                     capsys, tiny_encoder):
    import json

    run_dir = tmp_path / "run"
    _train(capsys, "res_hil", *tiny_pixels, "budget_transitions_override=30",
           "--out", str(run_dir))
    kept = run_dir / "base" / "encoder.pt"
    assert kept.read_bytes() == tiny_encoder.read_bytes()
    recorded = json.loads((run_dir / "config.json").read_text())["observation"]
    assert recorded == {"obs": "pixels", "image_size": TINY_IMAGE,
                        "encoder": common.load_encoder(tiny_encoder).fingerprint()}
    code = cli.main(["eval", "--policy", f"run:{run_dir}", "--episodes", "2", "--json",
                     "--quiet"])
    out = capsys.readouterr()
    assert code == 0, out.err
    assert json.loads(out.out)["episodes"] == 2


def test_a_pixel_base_evaluates_with_its_encoder_and_only_with_it(tiny_pixels, tmp_path,
                                                                  capsys):
    import json

    from reshil.encoder import ResNetEncoder, save_encoder

    base = next(item for item in tiny_pixels if item.startswith("base.checkpoint="))
    base = base.removeprefix("base.checkpoint=")
    encoder = next(item for item in tiny_pixels if item.startswith("encoder.weights="))
    encoder = encoder.removeprefix("encoder.weights=")
    argv = ["eval", "--task", "peg_in_hole_easy", "--policy", f"base:{base}",
            "--episodes", "1", "--json", "--quiet"]
    def code(*args):
        try:
            return cli.main([*argv, *args])
        except SystemExit as exit:
            return exit.code

    assert code("--encoder", encoder) == 0
    assert json.loads(capsys.readouterr().out)["episodes"] == 1
    assert code() == 2
    assert "is a pixel base (32 px" in capsys.readouterr().err
    other = save_encoder(tmp_path / "other.pt", ResNetEncoder().freeze())
    assert code("--encoder", str(other)) == 2
    assert "the one given is" in capsys.readouterr().err


def test_a_recorded_state_dataset_rerenders_as_the_pixel_dataset_of_its_episodes(
        tmp_path, tiny_encoder):
    encoder = common.load_encoder(tiny_encoder)
    state, _ = demos.collect("vent_insertion", episodes=2, seed=3, out=tmp_path / "state")
    pixels, _ = demos.collect("vent_insertion", episodes=2, seed=3, out=tmp_path / "pixels",
                              image_size=TINY_IMAGE, encoder=encoder)
    done = []
    path, metadata = demos.rerender(state, tmp_path / "rerendered", encoder=encoder,
                                    image_size=TINY_IMAGE, progress=done.append)
    assert done == [1, 2]
    again, facts = demos.load_dataset(path)
    direct, direct_facts = demos.load_dataset(pixels)
    for key in direct.keys(True, True):  # all but the observations: the recorded values
        if keys.OBSERVATION not in key:
            assert torch.equal(again[key], direct[key]), key
    # the replay steps the recorded float32 actions, the demonstrator stepped float64 ones
    for key in (keys.OBSERVATION, ("next", keys.OBSERVATION)):
        torch.testing.assert_close(again[key], direct[key], rtol=0, atol=1e-3)
    for name in ("observation", "observation_keys", "observation_dim", "episode_attempts"):
        assert facts[name] == direct_facts[name]
    with pytest.raises(ValueError, match="does not hold state observations"):
        demos.rerender(pixels, tmp_path / "twice", encoder=encoder, image_size=TINY_IMAGE)


def test_demos_collect_records_pixel_datasets_from_the_command_line(tmp_path, tiny_encoder,
                                                                   capsys):
    encoder = common.load_encoder(tiny_encoder)
    direct, _ = demos.collect("peg_in_hole_easy", episodes=1, seed=2, out=tmp_path / "direct",
                              image_size=TINY_IMAGE, encoder=encoder)
    out = tmp_path / "cli"
    assert cli.main(["demos", "collect", "--task", "peg_in_hole_easy", "--n", "1", "--seed",
                     "2", "--out", str(out), "--obs", "pixels", "--image-size",
                     str(TINY_IMAGE), "--encoder", str(tiny_encoder), "--quiet"]) == 0
    assert "wrote 1 demonstrations" in capsys.readouterr().out
    ours, facts = demos.load_dataset(out)
    theirs, direct_facts = demos.load_dataset(direct)
    assert facts["observation"] == direct_facts["observation"]
    assert facts["observation"]["obs"] == "pixels"
    for key in theirs.keys(True, True):
        assert torch.equal(ours[key], theirs[key]), key
    with pytest.raises(SystemExit) as exit:
        cli.main(["demos", "collect", "--task", "peg_in_hole_easy", "--n", "1", "--out",
                  str(tmp_path / "bad"), "--obs", "pixels", "--image-size", "8",
                  "--encoder", str(tiny_encoder)])
    assert exit.value.code == 2
    assert "--image-size must be in [16, 480]" in capsys.readouterr().err


def test_a_batched_pixel_env_steps_some_sub_envs_and_encodes_them_as_one_env_does(
        tiny_encoder):
    """A partial step (evaluation steps only the sub-envs whose episode runs) writes the
    stepped sub-envs' entries into the batch's."""
    encoder = common.load_encoder(tiny_encoder)
    batched = tasks.make_batched_env("peg_in_hole_easy", 3, seed=0, obs="pixels",
                                     image_size=TINY_IMAGE, encoder=encoder)
    single = tasks.make_env("peg_in_hole_easy", seed=0, obs="pixels", image_size=TINY_IMAGE,
                            encoder=encoder)
    td = batched.reset()
    alone = single.reset()
    torch.testing.assert_close(td[keys.OBSERVATION][0], alone[keys.OBSERVATION])
    td[keys.ACTION] = torch.full((3, 6), 0.3)
    td["_step"] = torch.tensor([True, False, True])
    out = batched.step(td)["next"]
    alone[keys.ACTION] = torch.full((6,), 0.3)
    torch.testing.assert_close(out[keys.OBSERVATION][0],
                               single.step(alone)["next", keys.OBSERVATION])
    assert out[keys.OBSERVATION].shape == (3, 24 + 2 * 512)
