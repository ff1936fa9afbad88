"""Model-free pieces: config validation, vector providers, the conditioning wrapper, the features layer, CIs."""

import argparse
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from pydantic import ValidationError
from stable_baselines3.common.vec_env import DummyVecEnv

import inclet.envs  # noqa: F401
from inclet.client.standardization import Standardization
from inclet.envs.instructions import instruction_texts, instructions, tasks
from inclet.envs.instructions import task as ins_task
from inclet.trainer.api.routes import RunRequest
from inclet.trainer.cli import _overrides, build_parser
from inclet.trainer.commands.main_job import main_config
from inclet.trainer.outputs.intervals import wilson_interval
from inclet.trainer.outputs.report import experiment_command
from inclet.trainer.run.config import DEFAULT_PRESET, METHODS, PRESETS, RunConfig, merge_overrides
from inclet.trainer.run.policy import InstructionFeatures
from inclet.trainer.run.ppo import build_ppo
from inclet.trainer.runs.experiment import Experiment, ExperimentSpec
from inclet.trainer.vectors.providers import OneHotVectors, OracleVectors, split_texts
from inclet.trainer.vectors.wrappers import VecInstructionConditioned
from tests.envs.tiny_mission_env import declaration


def test_config_defaults_are_the_measured_ones() -> None:
    config = RunConfig(env="inclet/ClevrRobot-v0", total_steps=1000)
    assert config.env == "clevr_robot" and config.preset == "recommended"
    assert config.method == "inclet-grounded-onepass" and config.vector_components == 16  # the preset's method and read
    assert config.ppo.learning_rate == 1e-3
    assert config.ppo.batch_size == 256 and config.ppo.n_minibatches == 8
    assert config.ppo.rollout_size == 2_048 and config.n_steps * config.n_envs == 2_048
    assert config.ppo.ent_coef == 0.01 and config.ppo.normalize_reward
    assert not config.eval_deterministic
    assert config.ppo.pi_layers == config.ppo.vf_layers == [32, 64, 64]
    assert config.encoder.k == 16 and config.encoder.n == 10
    assert config.eval_episodes == 40


def test_the_recommended_preset_reads_its_own_method_through_components_and_others_as_before() -> None:
    assert RunConfig(env="clevr_robot", total_steps=1, method="inclet-grounded-onepass").vector_components == 16
    other = RunConfig(env="clevr_robot", total_steps=1, method="sentence")
    assert other.preset == "recommended" and other.vector_components is None and other.vector_linear_dim == 16
    explicit = RunConfig(env="clevr_robot", total_steps=1, vector_components=None)  # explicit values win
    assert explicit.method == PRESETS[DEFAULT_PRESET].method and explicit.vector_components is None
    # a config.json of an earlier version names its preset by an earlier name and every field: nothing changes
    saved = RunConfig(env="clevr_robot", total_steps=1, method="inclet").model_dump(mode="json")
    old = RunConfig.model_validate({**saved, "preset": "default", "method": "inclet-grounded-onepass"})
    assert old.preset == "recommended" and old.vector_components is None and old.encoder.n == 5


def test_the_paper_preset_gives_the_papers_method_and_table_2() -> None:
    config = RunConfig(env="clevr_robot", total_steps=1000, preset="paper")
    assert config.preset == "paper" and config.method == "inclet" and config.vector_components is None
    assert RunConfig(env="clevr_robot", total_steps=1000, preset="paper-table2") == config  # its earlier name
    assert config.ppo.batch_size == 128 and config.ppo.n_minibatches == 160
    assert config.ppo.rollout_size == 20_480 and config.n_steps * config.n_envs == 20_480
    assert config.ppo.ent_coef == 0.1 and not config.ppo.normalize_reward
    assert config.ppo.learning_rate == 3e-4 and config.ppo.pi_layers == [32, 64, 64]
    # explicit values win over the preset, field by field
    tuned = RunConfig(env="clevr_robot", total_steps=1000, preset="paper", ppo={"ent_coef": 0.05})
    assert tuned.ppo.ent_coef == 0.05 and tuned.ppo.n_minibatches == 160
    # the saved config reloads to the same values
    assert RunConfig.model_validate(config.model_dump(mode="json")) == config
    with pytest.raises(ValidationError):
        RunConfig(env="clevr_robot", total_steps=1000, preset="paper-table3")


@pytest.mark.parametrize(
    "bad",
    [
        {"env": "atari"},
        {"method": "gpt"},
        {"total_steps": 0},
        {"n_envs": 7},  # does not divide the rollout
        {"tasks": ["red_behind_nothing"]},
        {"ppo": {"typo": 1}},
        {"encoder": {"n": 20}},  # the encoder's own bound (MAX_DEMOS), not a run that fails once started
        {"encoder": {"k": 0}},
    ],
)
def test_config_rejects(bad: dict) -> None:
    with pytest.raises(ValidationError):
        RunConfig.model_validate(merge_overrides({"env": "clevr_robot", "total_steps": 100}, bad))


def test_vector_scaling_unit_norm_is_the_default_and_its_former_name_unit_still_reads() -> None:
    assert RunConfig(env="clevr_robot", total_steps=1000).vector_scaling == "unit-norm"
    saved = RunConfig(env="clevr_robot", total_steps=1000, vector_scaling="unit")  # a config.json of before
    assert saved.vector_scaling == "unit-norm" and saved.model_dump(mode="json")["vector_scaling"] == "unit-norm"
    with pytest.raises(ValidationError):
        RunConfig(env="clevr_robot", total_steps=1000, vector_scaling="units")


def test_standardization_uses_float64_statistics_and_unit_norm_divides_by_sqrt_dim() -> None:
    train = np.random.default_rng(0).normal(100.0, 0.5, (30, 8)).astype(np.float32)
    fitted = Standardization.fit(train)
    exact = train.astype(np.float64)
    expected = (train - exact.mean(axis=0)) / np.maximum(exact.std(axis=0), 1e-6)
    np.testing.assert_array_equal(fitted(train), expected)
    np.testing.assert_allclose(Standardization.fit(train, unit_norm=True).scale, fitted.scale * np.sqrt(8))
    assert fitted.to_json() == {"mean": fitted.mean.tolist(), "std": fitted.scale.tolist()}


def test_principal_components_keep_the_standardised_geometry_in_k_dimensions() -> None:
    rng = np.random.default_rng(1)
    train = rng.normal(5.0, 3.0, (20, 12)) * rng.uniform(0.1, 10.0, 12)  # dimensions of very different spread
    standardised = Standardization.fit(train)(train)
    full = Standardization.fit(train, components=12)  # as many axes as dimensions: a rotation
    assert full.dim == 12 and full(train).shape == (20, 12)
    distances = np.linalg.norm(standardised[:, None] - standardised[None], axis=2)
    projected = full(train)
    np.testing.assert_allclose(np.linalg.norm(projected[:, None] - projected[None], axis=2), distances, atol=1e-9)
    # The first axes keep the most variance, unit_norm brings the train vectors to norm 1 on average.
    three = Standardization.fit(train, components=3, unit_norm=True)
    assert three.dim == 3 and np.isclose(np.mean(np.sum(three(train) ** 2, axis=1)), 1.0)
    variances = projected.var(axis=0)
    assert np.all(np.diff(variances) <= 1e-9)
    np.testing.assert_allclose(three(train) * np.sqrt(variances[:3].sum()), projected[:, :3], atol=1e-9)
    # A refit gives the same axes (signs included); vector_scaling.json reloads to the same map.
    np.testing.assert_array_equal(Standardization.fit(train, components=3, unit_norm=True).components, three.components)
    reloaded = Standardization.from_json(three.to_json())
    np.testing.assert_array_equal(reloaded(train[:2]), three(train[:2]))
    assert Standardization.from_json(Standardization.fit(train).to_json()).components is None
    with pytest.raises(ValueError, match="at most 12"):
        Standardization.fit(train, components=13)


def test_projected_vectors_are_read_directly_and_need_a_scaling() -> None:
    base = {"env": "clevr_robot", "total_steps": 1000, "method": "inclet-grounded-norp"}
    assert RunConfig(**base).vector_linear_dim == 16  # a hidden-size embedding: its own linear layer
    assert RunConfig(**base, vector_components=16).vector_linear_dim is None
    assert RunConfig(**base, vector_components=16, vector_input="linear").vector_linear_dim == 16
    with pytest.raises(ValidationError, match="vector_scaling"):
        RunConfig(**base, vector_components=16, vector_scaling="none")


def test_the_main_job_trains_its_preset_and_a_named_method_by_the_same_rule() -> None:
    def args(**given: object) -> argparse.Namespace:
        return argparse.Namespace(**{"steps": 430_080, "seed": 0, "eval_every": 61_440, "preset": "recommended",
                                     "method": None, **given})  # fmt: skip

    chosen = main_config(args(), {})
    assert chosen.method == PRESETS[DEFAULT_PRESET].method and chosen.vector_linear_dim is None
    assert chosen.vector_components == PRESETS[DEFAULT_PRESET].read["vector_components"]
    assert main_config(args(), {"vector_components": None}).vector_linear_dim == 16
    assert main_config(args(method="inclet"), {}).vector_components is None
    paper = main_config(args(preset="paper"), {})
    assert paper.method == "inclet" and paper.ppo.n_minibatches == 160


def test_every_encoder_method_plus_onehot_and_oracle() -> None:
    paper = {"inclet", "inclet-last", "inclet-norp", "llm", "llm-rp", "sentence", "onehot", "oracle"}
    ours = {
        "inclet-grounded",
        "inclet-grounded-norp",
        "inclet-grounded-task",
        "inclet-grounded-inner",
        "inclet-grounded-copy",
        "inclet-grounded-onepass",
        "inclet-sentence",
        "inclet-restate-sentence",
        "sentence-rp",
    }
    assert set(METHODS) == paper | ours


def test_an_experiments_command_is_rebuilt_from_its_grid() -> None:
    grid = {"env": "franka_kitchen", "methods": ["oracle", "sentence"], "seeds": [0, 1], "total_steps": 300000,
            "overrides": {"vector_input": "linear", "ppo": {"ent_coef": 0.05, "pi_layers": [64, 64]}}}  # fmt: skip
    command = experiment_command(grid)
    assert command == (
        "inclet-trainer experiment --env franka_kitchen --methods oracle,sentence --seeds 0,1 --steps 300000 "
        "--set vector_input=linear --set ppo.ent_coef=0.05 --set ppo.pi_layers=[64,64]"
    )
    args = build_parser().parse_args(["experiment", "--out", "x", *command.split()[2:]])
    assert _overrides(args.overrides) == grid["overrides"]  # the CLI reads back the very overrides


def test_merge_overrides_is_deep() -> None:
    merged = merge_overrides({"a": 1, "ppo": {"x": 1, "y": 2}}, {"ppo": {"y": 3}, "b": 4})
    assert merged == {"a": 1, "ppo": {"x": 1, "y": 3}, "b": 4}


@pytest.mark.parametrize("env", ["clevr_robot", "franka_kitchen"])
def test_onehot_indexes_every_distinct_instruction_and_oracle_the_task(env: str) -> None:
    onehot, oracle = OneHotVectors(env), OracleVectors(env)
    texts = instruction_texts(env)
    assert onehot.dim == len(texts)
    assert oracle.dim == len(tasks(env))
    seen = {tuple(onehot.vector(t, 0)) for t in texts}
    assert len(seen) == len(texts)
    for sentence in instructions(env, "all"):
        assert oracle.vector(sentence.text, sentence.task_index).argmax() == sentence.task_index


def test_where_whole_tasks_are_held_out_the_oracle_codes_the_parts_of_the_goal() -> None:
    oracle = OracleVectors("babyai_gotolocal")
    assert oracle.dim == 6 + 3  # colours, then object types
    red_key = oracle.vector("go to the red key", ins_task("babyai_gotolocal", "red_key").index)  # a held-out pair
    red_ball = oracle.vector("go to the red ball", ins_task("babyai_gotolocal", "red_ball").index)
    blue_key = oracle.vector("go to the blue key", ins_task("babyai_gotolocal", "blue_key").index)
    assert red_key.sum() == 2 and red_key[0] == 1 and red_key[6 + 2] == 1  # red, key
    np.testing.assert_array_equal(red_key, red_ball[:6].tolist() + blue_key[6:].tolist())  # parts training saw
    codes = {tuple(oracle.vector("", t.index)) for t in tasks("babyai_gotolocal")}
    assert len(codes) == 18  # still one code per task


def test_a_train_only_onehot_codes_an_unseen_instruction_as_zeros() -> None:
    onehot = OneHotVectors("clevr_robot", columns="train")
    train = [s.text for s in instructions("clevr_robot", "train")]
    assert onehot.dim == len(set(train)) == 72
    assert {tuple(onehot.vector(t, 0)) for t in train} == {tuple(row) for row in np.eye(72)}
    for sentence in instructions("clevr_robot", "test"):
        assert not onehot.vector(sentence.text, sentence.task_index).any()
    for columns in ("all", "train"):  # a string outside the env's catalogue is refused, whatever the span
        with pytest.raises(KeyError, match="not one of the env's instructions"):
            OneHotVectors("clevr_robot", columns=columns).vector("Juggle the red ball", 0)


def test_split_texts_follow_the_task_subset() -> None:
    config = RunConfig(env="clevr_robot", total_steps=10, tasks=["red_behind_blue"])
    assert len(split_texts(config, "train")) == 9 and len(split_texts(config, "test")) == 9
    assert set(split_texts(config, "train")).isdisjoint(split_texts(config, "test"))


def test_wrapper_appends_the_episodes_instruction_vector() -> None:
    inner = DummyVecEnv([lambda: gym.make("inclet/ClevrRobot-v0", split="test")])
    env = VecInstructionConditioned(inner, OneHotVectors("clevr_robot"))
    index = {t: i for i, t in enumerate(instruction_texts("clevr_robot"))}
    assert env.observation_space.shape == (10 + 144,)
    for seed in range(5):
        env.seed(seed)
        (obs,) = env.reset()
        info = inner.reset_infos[0]
        assert obs.shape == env.observation_space.shape and obs.dtype == np.float32
        assert info["split"] == "test"
        assert obs[10:].argmax() == index[info["instruction"]] and obs[10:].sum() == 1
        np.testing.assert_allclose(obs[:10], inner.envs[0].unwrapped.ball_positions().ravel(), atol=1e-6)
        (obs,), *_ = env.step(np.array([env.action_space.sample()]))
        assert obs[10:].argmax() == index[info["instruction"]]  # constant through the episode


def test_raw_embeddings_go_through_a_trainable_linear_layer() -> None:
    space = gym.spaces.Box(-np.inf, np.inf, shape=(10 + 576,), dtype=np.float32)
    raw = InstructionFeatures(space, state_dim=10, linear_dim=16)
    assert raw.features_dim == 26
    obs = torch.randn(3, 586)
    out = raw(obs)
    assert out.shape == (3, 26)
    torch.testing.assert_close(out[:, :10], obs[:, :10])  # the state passes through
    assert raw.linear is not None and raw.linear.weight.requires_grad
    projected = InstructionFeatures(gym.spaces.Box(-np.inf, np.inf, shape=(26,)), state_dim=10)
    assert projected.features_dim == 26 and projected.linear is None and projected.vector_mlp is None


@pytest.mark.parametrize(("vector_input", "linear_out"), [("auto", None), ("linear", 16)])
def test_the_built_policy_reads_a_one_hot_as_vector_input_says(
    tmp_path: Path, vector_input: str, linear_out: int | None
) -> None:
    config = RunConfig(env="clevr_robot", method="onehot", total_steps=64, n_envs=2, vector_input=vector_input)
    env = VecInstructionConditioned(DummyVecEnv([lambda: gym.make(config.gym_id)] * 2), OneHotVectors("clevr_robot"))
    policy = build_ppo(config, env, state_dim=10, tb_dir=tmp_path).policy
    for extractor in (policy.pi_features_extractor, policy.vf_features_extractor):
        linear = extractor.linear
        assert (linear.out_features if linear is not None else None) == linear_out
        assert extractor.features_dim == 10 + (linear_out or 144)  # what the nets' first layer receives


def one_hot_clevr() -> VecInstructionConditioned:
    envs = DummyVecEnv([lambda: gym.make("inclet/ClevrRobot-v0")])
    return VecInstructionConditioned(envs, OneHotVectors("clevr_robot"))


def test_zero_task_columns_start_every_instruction_from_the_same_policy(tmp_path: Path) -> None:
    env = one_hot_clevr()
    nets = {}
    for init in ("orthogonal", "zero"):
        config = RunConfig(env="clevr_robot", method="onehot", total_steps=64, n_envs=1, task_columns_init=init)
        nets[init] = build_ppo(config, env, state_dim=10, tb_dir=tmp_path).policy.mlp_extractor
    state = torch.randn(1, 10)
    two_instructions = torch.cat([torch.cat([state, torch.eye(144)[[i]]], dim=1) for i in (0, 5)])
    for net in (nets["zero"].policy_net, nets["zero"].value_net):
        out = net(two_instructions)
        torch.testing.assert_close(out[0], out[1])  # the instruction changes nothing yet
        weight = net[0].weight.detach()
        assert weight[:, 10:].abs().max() == 0
        # the state's columns as orthogonal as a state-only net's: W^T W = 2 I over the 10 state inputs
        torch.testing.assert_close(weight[:, :10].T @ weight[:, :10], 2 * torch.eye(10), atol=1e-5, rtol=0)
    out = nets["orthogonal"].policy_net(two_instructions)
    assert not torch.allclose(out[0], out[1])  # SB3's init: each instruction starts from its own offset


def test_task_input_gain_makes_the_task_columns_learn_gain_times_as_fast(tmp_path: Path) -> None:
    env = one_hot_clevr()
    obs = torch.cat([torch.randn(8, 10), torch.eye(144)[torch.arange(8) % 2]], dim=1)  # two instructions
    moved = {}
    for gain in (1.0, 10.0):
        config = RunConfig(
            env="clevr_robot", method="onehot", total_steps=64, n_envs=1, task_columns_init="zero", task_input_gain=gain
        )
        policy = build_ppo(config, env, state_dim=10, tb_dir=tmp_path).policy
        assert policy.pi_features_extractor(obs)[0, 10:].max() == gain  # the vector, scaled
        policy.optimizer.zero_grad()
        policy.predict_values(obs).sum().backward()
        policy.optimizer.step()  # one Adam step: every weight moves by about the learning rate
        first = policy.mlp_extractor.value_net[0]
        # what instruction 0's column now adds to the first layer's units
        moved[gain] = (first.weight[:, 10] * gain).detach()
    assert moved[1.0].abs().max() > 0
    torch.testing.assert_close(moved[10.0], 10 * moved[1.0], rtol=1e-3, atol=1e-7)


def test_vector_layers_map_the_task_vector_before_the_nets() -> None:
    space = gym.spaces.Box(-np.inf, np.inf, shape=(10 + 16,), dtype=np.float32)
    features = InstructionFeatures(space, state_dim=10, vector_layers=[64, 32])
    assert features.features_dim == 10 + 32
    obs = torch.randn(4, 26)
    out = features(obs)
    torch.testing.assert_close(out[:, :10], obs[:, :10])
    assert out[:, 10:].abs().max() < 1  # tanh codes
    moved = obs.clone()
    moved[:, 10:] += 1.0
    assert not torch.allclose(features(moved)[:, 10:], out[:, 10:])  # the code depends on the vector
    raw = InstructionFeatures(gym.spaces.Box(-np.inf, np.inf, shape=(10 + 576,)), 10, linear_dim=16, vector_layers=[8])
    assert raw.features_dim == 18 and raw.linear is not None and raw.linear.out_features == 16


def test_gymnasium_ids_name_the_env_everywhere() -> None:
    assert RunRequest(env="inclet/ClevrRobot-v0", budget=1).env == "clevr_robot"
    assert RunRequest(env="inclet/FrankaKitchen-v0", budget=1).env == "franka_kitchen"
    assert RunConfig(env="inclet/ClevrRobot-v0", method="oracle", total_steps=1).env == "clevr_robot"
    for bad in ("CartPole-v1", {}, ["clevr_robot"], None):  # a validation error, never a TypeError (a 500)
        with pytest.raises(ValidationError):
            RunRequest(env=bad, budget=1)


def test_an_experiment_grid_refuses_overrides_its_own_fields_set() -> None:
    with pytest.raises(ValidationError, match=r"'seed' \(use 'seeds'\)"):
        ExperimentSpec(total_steps=1000, seeds=[0, 1], overrides={"seed": 5})
    with pytest.raises(ValidationError, match=r"'method' \(use 'methods'\)"):
        ExperimentSpec(total_steps=1000, overrides={"method": "oracle"})
    assert ExperimentSpec(total_steps=1000, overrides={"n_envs": 8}).run_config("oracle", 1).seed == 1


def test_wilson_interval() -> None:
    low, high = wilson_interval(20, 40)
    assert low == pytest.approx(0.3520, abs=1e-3) and high == pytest.approx(0.6480, abs=1e-3)
    assert wilson_interval(0, 40)[0] == 0.0 and 0 < wilson_interval(0, 40)[1] < 0.1
    assert wilson_interval(40, 40)[1] == 1.0


def test_encoder_options_are_the_wire_schemas_fields() -> None:
    from inclet.shared.schemas import EncodeRequest
    from inclet.trainer.run.config import EncoderOptions

    for name, field in EncoderOptions.model_fields.items():
        wire = EncodeRequest.model_fields[name]
        assert (field.default, field.metadata, field.description) == (wire.default, wire.metadata, wire.description)


def test_the_encoder_connection_is_resolved_once_with_the_runs_own_url_first() -> None:
    from inclet.trainer.settings import TrainerSettings

    settings = TrainerSettings(encoder_url="http://service:8000", encoder_token="s3cret-token", encoder_deadline_s=9)
    connection = settings.encoder()
    plain = connection.resolve(RunConfig(env="clevr_robot", total_steps=1))
    assert (plain.encoder_url, plain.encoder_deadline_s) == ("http://service:8000", 9)
    own = RunConfig(env="clevr_robot", total_steps=1, encoder_url="http://mine:1", encoder_deadline_s=3)
    assert connection.resolve(own) == own
    run = connection.for_run(own)
    assert (run.url, run.deadline_s, run.token.get_secret_value()) == ("http://mine:1", 3, "s3cret-token")
    local = connection.resolve(RunConfig(env="clevr_robot", method="oracle", total_steps=1))
    assert local.encoder_url is None  # a method that needs no encoder names none
    assert "s3cret-token" not in local.model_dump_json()  # the token never enters config.json


def test_a_runs_n_is_the_encoders_default_for_its_method_written_down() -> None:
    assert RunConfig(env="clevr_robot", method="inclet", total_steps=1).encoder.n == 5  # the paper's n
    grounded = RunConfig(env="clevr_robot", total_steps=1, method="inclet-grounded-norp")
    assert grounded.encoder.n == 10 and grounded.model_dump()["encoder"]["n"] == 10
    assert RunConfig(env="clevr_robot", total_steps=1, method="inclet-grounded", encoder={"n": 3}).encoder.n == 3


def test_an_env_declaration_fills_unset_run_settings_with_its_measured_defaults() -> None:
    env = declaration(run_defaults={"ppo": {"pi_layers": [8]}, "n_envs": 8})
    config = RunConfig(env=env, method="oracle", total_steps=100)
    assert config.ppo.pi_layers == [8] and config.n_envs == 8 and config.ppo.vf_layers == [32, 64, 64]
    explicit = RunConfig(env=env, method="oracle", total_steps=100, ppo={"pi_layers": [4]}, preset="paper")
    assert explicit.ppo.pi_layers == [4] and explicit.n_envs == 16  # the run's own settings, then its preset's, win
    assert RunConfig.model_validate_json(config.model_dump_json()) == config  # config.json holds them resolved


def test_an_open_envs_oracle_codes_the_parts_its_declaration_names() -> None:
    open_env = declaration(tasks=[])
    with pytest.raises(ValidationError, match="oracle codes the env's declared tasks"):
        RunConfig(env=open_env, method="oracle", total_steps=100)
    parts = {"side": ["left", "right"], "pace": ["walk", "head"]}
    config = RunConfig(env={**open_env, "mission_parts": parts}, method="oracle", total_steps=100)
    with pytest.raises(ValidationError, match="onehot codes the env's declared tasks"):
        RunConfig(env={**open_env, "mission_parts": parts}, method="onehot", total_steps=100)
    oracle = OracleVectors(config.declaration)
    assert oracle.dim == 3 + 3  # each part's words and a slot for "names none"
    assert oracle.vector("walk to the left end", -1).tolist() == [1, 0, 0, 1, 0, 0]
    assert oracle.vector("go right", -1).tolist() == [0, 1, 0, 0, 0, 1]


def test_a_grid_gives_the_runs_of_an_unfilled_last_round_the_idle_cpus() -> None:
    assert Experiment.threads_per_run(15, 2, 2) == [1] * 14 + [2]  # the 15 runs of a 5 x 3 grid on 2 cores
    assert Experiment.threads_per_run(16, 2, 2) == [1] * 16
    assert Experiment.threads_per_run(1, 2, 2) == [2]
    assert Experiment.threads_per_run(13, 4, 2) == [1] * 12 + [2]  # 2 nodes of 2 CPUs: at most a node's
    assert Experiment.threads_per_run(3, 8, 8) == [2, 2, 2]
    assert Experiment.threads_per_run(0, 2, 2) == []
