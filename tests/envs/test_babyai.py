"""BabyAI GoToLocal, the built-in declaration of minigrid's level: its own missions, drawn per split, held-out
colour x object pairs, real minigrid."""

import numpy as np
import pytest
from minigrid.utils.baby_ai_bot import BabyAIBot

from inclet.envs import instructions as ins
from inclet.envs.adapter import DeclaredEnv
from inclet.envs.declaration import builtin
from inclet.envs.vector import ThreadedVecEnv

ENV = ins.BABYAI_GOTOLOCAL
STATE_DIM = 7 * 7 * (11 + 6 + 3) + 4  # each cell's object, colour and state, and the direction, as one-hots


def make(split: str, tasks: list[str] | None = None) -> DeclaredEnv:
    return DeclaredEnv(builtin(ENV), split, tasks)


def test_the_test_split_holds_out_pairs_whose_colour_and_object_training_sees() -> None:
    tasks = ins.tasks(ENV)
    assert len(tasks) == 18 and tasks[0].id == "red_ball" and tasks[0].goal == ("red", "ball")
    train, test = ins.instructions(ENV, "train"), ins.instructions(ENV, "test")
    assert len(train) == 24 and len(test) == 12
    train_tasks, test_tasks = {s.task_id for s in train}, {s.task_id for s in test}
    assert not train_tasks & test_tasks  # a held-out pair is never trained, in any phrasing
    trained_colours = {ins.task(ENV, t).goal[0] for t in train_tasks}
    trained_objects = {ins.task(ENV, t).goal[1] for t in train_tasks}
    assert all(ins.task(ENV, t).goal[0] in trained_colours for t in test_tasks)
    assert all(ins.task(ENV, t).goal[1] in trained_objects for t in test_tasks)
    assert {s.text for s in ins.instructions(ENV, "all", "red_ball")} == {"go to the red ball", "go to a red ball"}
    with pytest.raises(ValueError, match="no novel phrasings"):
        ins.novel_phrasings(ENV)


@pytest.mark.parametrize("split", ["train", "test"])
def test_episodes_start_with_missions_of_their_split_and_repeat_for_a_seed(split: str) -> None:
    env = make(split)
    texts = {s.text for s in ins.instructions(ENV, split)}
    seen = set()
    for seed in range(60):
        obs, info = env.reset(seed=seed)
        assert info["instruction"] in texts and info["split"] == split and not info["is_success"]
        assert ins.task(ENV, info["task_id"]).index == info["task_index"]
        assert obs.shape == (STATE_DIM,) and obs.dtype == np.float32 and obs.min() >= 0 and obs.max() <= 1
        assert obs[-4:].sum() == 1  # the direction, one-hot
        assert (obs[:-4].reshape(49, 20).sum(axis=1) == 3).all()  # a cell: one object, one colour, one state
        seen.add(info["task_id"])
    assert len(seen) == (12 if split == "train" else 6)  # every task of the split comes up
    first, again = env.reset(seed=7), env.reset(seed=7)
    assert np.array_equal(first[0], again[0]) and first[1] == again[1]
    other = env.reset(seed=8)
    assert not (np.array_equal(first[0], other[0]) and first[1] == other[1])


def test_the_level_reports_success_when_its_own_bot_reaches_the_target() -> None:
    env = make("test")
    for seed in range(3):
        _, info = env.reset(seed=seed)
        bot = BabyAIBot(env.env.unwrapped)
        for _ in range(64):
            _, reward, terminated, truncated, info = env.step(bot.replan())
            if terminated or truncated:
                break
        assert terminated and info["is_success"] and reward > 0
    _, info = env.reset(seed=0)
    for _ in range(64):  # turning left on the spot reaches nothing: the episode times out, unsuccessful
        _, reward, terminated, truncated, info = env.step(0)
        if terminated or truncated:
            break
    assert truncated and not terminated and not info["is_success"] and reward == 0


def test_options_fix_the_instruction_or_the_task_and_refuse_others() -> None:
    env = make("train")
    _, info = env.reset(seed=0, options={"instruction": "go to a red key"})  # a held-out pair's, asked for
    assert info["instruction"] == "go to a red key" and info["split"] == "test"
    _, info = env.reset(seed=0, options={"task_id": "green_ball"})
    assert info["task_id"] == "green_ball" and info["split"] == "train"
    with pytest.raises(ValueError, match="not one of this env's tasks"):
        env.reset(options={"instruction": "go to the red door"})
    with pytest.raises(ValueError, match="no train phrasing"):
        env.reset(options={"task_id": "red_key"})  # held out: test missions only
    only = make("train", ["blue_box"])
    assert {only.reset(seed=s)[1]["task_id"] for s in range(5)} == {"blue_box"}


def test_a_threaded_vec_env_steps_it_with_auto_resets() -> None:
    env = ThreadedVecEnv([lambda: make("train")] * 4, threads=2)
    obs = env.reset()
    assert obs.shape == (4, STATE_DIM)
    episodes = 0
    for _ in range(200):
        obs, _, dones, infos = env.step(np.random.default_rng(0).integers(0, 7, size=4))
        for i in np.flatnonzero(dones):
            episodes += 1
            assert infos[i]["split"] == "train" and infos[i]["terminal_observation"].shape == (STATE_DIM,)
    assert episodes >= 4  # 64-step episodes at most
    env.close()


def test_the_pickuploc_example_fits_its_level_and_its_oracle_reads_every_mission() -> None:
    """The worked example of the README, as a user runs it: an open set of PickupLoc missions, purple held out."""
    from pathlib import Path

    from inclet.envs.adapter import probe
    from inclet.envs.declaration import load

    path = Path(__file__).resolve().parents[2] / "examples" / "envs" / "babyai_pickuploc.json"
    decl = load(path)
    assert decl.open and decl.has_test_split
    readme = (path.parents[2] / "README.md").read_text()
    assert "```json\n" + path.read_text() + "```" in readme  # the README shows the file as it is
    probe(decl)
    missions = {split: set() for split in ("train", "test")}
    for split in missions:
        env = DeclaredEnv(decl, split)
        for seed in range(40):
            missions[split].add(env.reset(seed=seed)[1]["instruction"])
    assert all("purple" in m for m in missions["test"]) and not any("purple" in m for m in missions["train"])
    for mission in missions["train"] | missions["test"]:
        colour, kind, place = decl.mission_goal(mission)
        assert kind is not None or " object" in mission, mission  # every mission names its object's type or none
        assert (colour is None) == (not any(c in mission for c in decl.mission_parts["colour"])), mission
        assert (place is None) == (" you" not in mission and " your " not in mission), mission
