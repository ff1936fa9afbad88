"""The paper's instruction sets: sizes, splits, verbatim sentences and the selection API."""

import numpy as np
import pytest

from inclet.envs import instructions as ins

TABLE_1 = [
    ("red", "behind", "blue"),
    ("blue", "to the left of", "green"),
    ("green", "in front of", "purple"),
    ("purple", "to the right of", "cyan"),
    ("green", "behind", "blue"),
    ("purple", "to the left of", "green"),
    ("cyan", "in front of", "purple"),
    ("blue", "to the right of", "red"),
]


def test_clevr_tasks_are_table_1_in_order():
    assert [t.goal for t in ins.tasks("clevr_robot")] == TABLE_1
    assert [t.index for t in ins.tasks("clevr_robot")] == list(range(8))


def test_kitchen_tasks():
    assert [t.goal[0] for t in ins.tasks("franka_kitchen")] == [
        "bottom burner",
        "kettle",
        "light switch",
        "slide cabinet",
    ]


@pytest.mark.parametrize(
    ("env", "n_tasks", "n_train", "n_test"), [("clevr_robot", 8, 9, 9), ("franka_kitchen", 4, 10, 5)]
)
def test_sizes_and_disjoint_splits(env, n_tasks, n_train, n_test):
    train, test, every = (ins.instructions(env, s) for s in ("train", "test", "all"))
    assert len(every) == n_tasks * (n_train + n_test)
    assert len(train) == n_tasks * n_train and len(test) == n_tasks * n_test
    assert not {s.text for s in train} & {s.text for s in test}
    assert len({s.text for s in every}) == len(every)
    assert ins.instruction_texts(env) == [s.text for s in every]
    for t in ins.tasks(env):
        assert len(ins.instructions(env, "train", t.id)) == n_train
        assert len(ins.instructions(env, "test", t.id)) == n_test
        assert all(s.task_index == t.index for s in ins.instructions(env, "all", t.id))


def test_clevr_templates_split_as_decided():
    train = [s.text for s in ins.instructions("clevr_robot", "train", "red_behind_blue")]
    test = [s.text for s in ins.instructions("clevr_robot", "test", "red_behind_blue")]
    tail = "the red ball behind the blue ball"
    assert train == [
        f"Push {tail}",
        f"Can you push {tail}",
        f"Can you help me push {tail}",
        f"Is {tail}",
        "Is there any red ball behind the blue ball",
        "The red ball moves behind the blue ball",
        "The red ball is being pushed behind the blue ball",
        "The red ball is pushed behind the blue ball",
        "The red ball was moved behind the blue ball",
    ]
    assert test == [
        f"Can you move {tail}",
        f"Can you keep {tail}",
        f"Can you help me move {tail}",
        f"Can you help me keep {tail}",
        f"Move {tail}",
        f"Keep {tail}",
        "The red ball is being moved behind the blue ball",
        "The red ball is moved behind the blue ball",
        "The red ball was pushed behind the blue ball",
    ]
    assert "Is there any blue ball to the right of the red ball" in ins.instruction_texts("clevr_robot")


def test_kitchen_sentences_verbatim_and_split_by_position():
    kettle = ins.instructions("franka_kitchen", "all", "kettle")
    assert kettle[4].text == "It\u2019s tea time! Could you turn on the stove and place the kettle on top?"
    assert kettle[4].split == "train"
    assert kettle[13].text.startswith("Let\u2019s make some tea.") and kettle[13].split == "test"
    switch = ins.instructions("franka_kitchen", "all", "light_switch")
    assert switch[0].text == "Please turn on the lights"
    assert [s.split for s in switch] == ["train"] * 10 + ["test"] * 5
    assert switch[10].text == "Can you switch on the lights in here, please?"
    burner = ins.instructions("franka_kitchen", "test", "bottom_burner")
    assert burner[1].text == "The bottom burner is activated."


def test_pick_is_seeded_and_honours_options():
    pool = ins.tasks("clevr_robot")
    first = ins.pick("clevr_robot", pool, "train", np.random.default_rng(7), {})
    assert first == ins.pick("clevr_robot", pool, "train", np.random.default_rng(7), {})
    rng = np.random.default_rng(0)
    for _ in range(50):
        task, sentence = ins.pick("clevr_robot", pool, "test", rng, {})
        assert sentence.split == "test" and sentence.task_id == task.id
    task, sentence = ins.pick("clevr_robot", pool, "train", rng, {"task_id": "cyan_in_front_of_purple"})
    assert task.id == "cyan_in_front_of_purple" and sentence.split == "train"
    text = "Keep the green ball behind the blue ball"
    task, sentence = ins.pick("clevr_robot", pool, "train", rng, {"instruction": text})
    assert (task.id, sentence.text, sentence.split) == ("green_behind_blue", text, "test")
    with pytest.raises(ValueError):
        ins.pick("clevr_robot", pool[:1], "train", rng, {"instruction": text})


def test_unknown_names_raise():
    with pytest.raises(ValueError):
        ins.tasks("atari")
    with pytest.raises(ValueError):
        ins.instructions("clevr_robot", "validation")
    with pytest.raises(KeyError):
        ins.select_tasks("franka_kitchen", ["microwave"])


@pytest.mark.parametrize(("env", "per_task"), [("clevr_robot", 4), ("franka_kitchen", 8)])
def test_novel_phrasings_cover_every_task_and_are_disjoint_from_the_splits(env, per_task):
    novel = ins.novel_phrasings(env)
    counts = {t.id: sum(s.task_id == t.id for s in novel) for t in ins.tasks(env)}
    assert set(counts.values()) == {per_task}
    assert all(s.split == "novel" and ins.task(env, s.task_id).index == s.task_index for s in novel)
    texts = [s.text.lower().rstrip(".?!") for s in novel]
    assert len(set(texts)) == len(texts)
    paper = {t.lower().rstrip(".?!") for t in ins.instruction_texts(env)}
    assert not set(texts) & paper
    with pytest.raises(ValueError):
        ins.novel_phrasings("atari")


def test_novel_clevr_phrasings_name_their_goal():
    for s in ins.novel_phrasings("clevr_robot"):
        first, relation, second = ins.task("clevr_robot", s.task_id).goal
        assert f"the {first} ball " in s.text and s.text.endswith(f" {relation} the {second} ball")
