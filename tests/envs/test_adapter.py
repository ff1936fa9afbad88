"""The env contract: a declared env in the trainer's form (flat state, standard info, splits by redrawing), and
declarations that do not fit their env refused with what is wrong."""

import numpy as np
import pytest
from pydantic import ValidationError

from inclet.envs.adapter import DeclarationError, DeclaredEnv, probe
from inclet.envs.declaration import EnvDeclaration, builtin
from tests.envs.tiny_mission_env import MISSIONS, declaration


def episode_missions(env: DeclaredEnv, n: int, **options) -> list[str]:
    env.reset(seed=0)
    return [env.reset(options=options or None)[1]["instruction"] for _ in range(n)]


def test_a_declared_env_gives_a_flat_state_and_the_standard_info() -> None:
    env = DeclaredEnv(EnvDeclaration.model_validate(declaration()), "train")
    obs, info = env.reset(seed=3)
    assert env.observation_space.shape == (4,) and obs.dtype == np.float32  # position, then last_move's one-hot
    assert obs[0] == pytest.approx(0.5) and obs[1:].tolist() == [1.0, 0.0, 0.0]
    side = info["task_id"]
    assert info["instruction"] in MISSIONS[side][:2] and info["split"] == "train"
    assert info["task_index"] == ("left", "right").index(side) and info["is_success"] is False
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(0 if side == "left" else 1)
    assert terminated and reward == 1.0 and info["is_success"] is True  # the env's own info key, read


def test_a_categorical_field_can_be_coded_as_one_hots() -> None:
    decl = EnvDeclaration.model_validate(declaration(state_scale={}, state_onehot={"position": [7]}))
    env = DeclaredEnv(decl, "train")
    obs, _ = env.reset(seed=0)
    assert env.observation_space.shape == (7 + 3,) and obs[:7].tolist() == [0, 0, 0, 1, 0, 0, 0]
    obs, *_ = env.step(1)
    assert obs[:7].argmax() == 4 and obs[:7].sum() == 1
    wrong = EnvDeclaration.model_validate(declaration(state_scale={}, state_onehot={"position": [7, 2]}))
    with pytest.raises(DeclarationError, match="last axis has 2 entries"):
        DeclaredEnv(wrong)


def test_episodes_are_redrawn_until_their_instruction_is_of_the_split() -> None:
    decl = EnvDeclaration.model_validate(declaration())
    train = set(episode_missions(DeclaredEnv(decl, "train"), 40))
    test = set(episode_missions(DeclaredEnv(decl, "test"), 20))
    assert train == {t for texts in MISSIONS.values() for t in texts[:2]}
    assert test == {"head to the left", "head to the right"}
    only_right = set(episode_missions(DeclaredEnv(decl, "train"), 10, task_id="right"))
    assert only_right <= set(MISSIONS["right"][:2])


def test_success_by_reward_and_an_open_instruction_set() -> None:
    decl = EnvDeclaration.model_validate(declaration(success={"reward_above": 0.5}, tasks=[]))
    env = DeclaredEnv(decl, "train")
    assert decl.open
    assert set(episode_missions(env, 40)) == {t for texts in MISSIONS.values() for t in texts}  # every mission
    _, info = env.reset(seed=1)
    assert info["task_id"] is None and info["task_index"] == -1
    wants_right = "right" in info["instruction"]
    for _ in range(3):
        _, reward, terminated, _, info = env.step(1)
    assert terminated and info["is_success"] == wants_right == (reward > 0.5)
    with pytest.raises(ValueError, match="declared without tasks"):
        env.reset(options={"task_id": "left"})


def test_an_open_instruction_set_holds_out_the_missions_a_pattern_matches() -> None:
    decl = EnvDeclaration.model_validate(declaration(tasks=[], held_out=["right"]))
    assert decl.has_test_split and decl.split_of_mission("go right") == "test"
    train = set(episode_missions(DeclaredEnv(decl, "train"), 30))
    test = set(episode_missions(DeclaredEnv(decl, "test"), 30))
    assert train == set(MISSIONS["left"]) and test == set(MISSIONS["right"])
    assert DeclaredEnv(decl, "test").reset(seed=0)[1]["split"] == "test"


def test_mission_parts_read_the_first_whole_word_of_each_part() -> None:
    parts = {"colour": ["red", "green"], "object": ["ball", "box"], "place": ["on your left", "left"]}
    decl = EnvDeclaration.model_validate(declaration(tasks=[], mission_parts=parts))
    assert decl.mission_goal("pick up the green box on your left") == ("green", "box", "on your left")
    assert decl.mission_goal("pick up a ball") == (None, "ball", None)  # "a" names no colour
    assert decl.mission_goal("put the red boxes by the green ball") == ("red", "ball", None)  # whole words, first
    assert decl.mission_goal("turn left") == (None, None, "left")


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"gym_id": "NoSuchLevel-v9"}, "'NoSuchLevel-v9' is not a registered Gymnasium id"),
        ({"gym_id": "tests.envs.tiny_mission_env:Nothing"}, "has no registered id or gymnasium.Env 'Nothing'"),
        ({"imports": ["no_such_package"]}, "cannot import 'no_such_package'"),
        ({"instruction": {"observation": "goal_text"}}, "the observation has no field 'goal_text'"),
        ({"instruction": {"info": "mission"}}, "the reset info has no 'mission'"),
        ({"state": ["position", "mission"], "state_scale": {}}, "field 'mission', a Text, cannot be flattened"),
        ({"tasks": [{"id": "left", "train": ["fly away"]}]}, "drew no instruction of"),
    ],
)
def test_a_declaration_that_does_not_fit_its_env_is_refused_with_the_reason(changes: dict, message: str) -> None:
    decl = EnvDeclaration.model_validate(declaration(**changes, max_resets=50))
    with pytest.raises(DeclarationError, match=message):
        probe(decl)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"instruction": {}}, 'exactly one of "info" or "observation"'),
        ({"success": {"info": "x", "reward_above": 0}}, 'exactly one of "info" or "reward_above"'),
        ({"name": "Go To Side"}, "String should match pattern"),
        ({"tasks": [{"id": "a", "train": ["go"]}, {"id": "b", "train": ["go"]}]}, "belongs to both 'a' and 'b'"),
        ({"tasks": [{"id": "a", "test": ["go"]}]}, "no task has a train phrasing"),
        ({"state_scale": {"speed": [2.0]}}, "state_scale names fields outside state"),
        ({"state_onehot": {"position": [7]}}, "scaled or one-hot, not both"),
        ({"colour": "red"}, "Extra inputs are not permitted"),
        ({"held_out": ["right"]}, "declared tasks are split by their phrasings"),
        ({"tasks": [], "held_out": ["(unclosed"]}, "is not a regular expression"),
        ({"mission_parts": {"side": ["left"]}}, "declared tasks give their goals' parts"),
        ({"tasks": [], "mission_parts": {"side": []}}, "each part lists non-empty words"),
    ],
)
def test_a_malformed_declaration_fails_validation(changes: dict, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        EnvDeclaration.model_validate(declaration(**changes))


def test_the_builtin_envs_are_declarations_with_the_papers_phrasings() -> None:
    from inclet.envs import instructions as ins

    for env in ins.ENVS:
        decl = builtin(env)
        for split in ("train", "test"):
            assert sorted(s.text for s in decl.instructions(split)) == sorted(
                s.text for s in ins.instructions(env, split)
            )
        assert [t.id for t in decl.task_list()] == [t.id for t in ins.tasks(env)]
    assert builtin("clevr_robot").samples_split and not builtin("babyai_gotolocal").samples_split
    probe(builtin("babyai_gotolocal"))
