"""The frozen "words don't give it away" split (issue 52): sizes, parts, task ids, and that each class is what it
says (the CLEVR-Robot inverses really are the inverse goals, rare words are rare, terse forms are short)."""

import hashlib
import json
import re
from collections import Counter
from importlib import resources

import numpy as np
import pytest

from inclet.envs import instructions as ins
from inclet.envs.clevr_robot import relation_holds

CLASSES = {
    "clevr_robot": ("inverse", "indirect", "rare_words", "terse"),
    "franka_kitchen": ("indirect", "inverse", "rare_words", "terse"),
    "babyai_gotolocal": ("new_verbs", "word_order", "rare_words", "terse"),
}
# The file is frozen at its commit: an edit, however small, fails here. A new split is a new file.
FROZEN_SHA256 = "8fde20b64df0a4fe8096440b0f0580ef574d85cea7d5d020802b622e5ca885ab"
# Function words, which any phrasing may share with the train instructions.
STOP = {"a", "an", "the", "to", "of", "in", "on", "by", "for", "with", "and", "so", "that", "it", "is", "was", "s"}
STOP |= {"can", "could", "would", "you", "me", "i", "there", "any", "here", "now", "please", "some", "up"}
# Words that name the task's objects and positions rather than the act: rare-word phrasings may keep them.
IDENTITY = {
    "clevr_robot": set(ins.clevr_colours()) | {"behind", "front", "left", "right"},
    "franka_kitchen": {"bottom", "top", "left", "right"},
    "babyai_gotolocal": {"red", "green", "blue", "purple", "yellow", "grey"},
}
CLEVR_COLOUR = {c: c for c in ins.clevr_colours()} | {
    "crimson": "red",
    "cobalt": "blue",
    "navy": "blue",
    "violet": "purple",
    "teal": "cyan",
}
DIRECTION = {"behind": (0, 1), "back": (0, 1), "front": (0, -1), "left": (-1, 0), "right": (1, 0)}
RELATION_OF = {"behind": "behind", "back": "behind", "front": "in front of", "left": "to the left of"}
RELATION_OF["right"] = "to the right of"


def words(text: str) -> list[str]:
    return re.findall(r"[a-z]+", text.lower().replace("\u2019", "'"))


def norm(text: str) -> str:
    return " ".join(words(text))


def file_data() -> dict:
    return json.loads(resources.files("inclet.envs").joinpath("data", "hard_phrasings.json").read_text("utf-8"))


def parse_clevr(text: str) -> tuple[str, str, str]:
    """(colour named first, the one direction word, colour named second) of a CLEVR-Robot phrasing."""
    colours = [CLEVR_COLOUR[w] for w in words(text) if w in CLEVR_COLOUR]
    directions = [w for w in words(text) if w in DIRECTION]
    assert len(colours) == 2 and len(directions) == 1, text
    return colours[0], directions[0], colours[1]


def test_file_is_frozen_and_says_so():
    raw = resources.files("inclet.envs").joinpath("data", "hard_phrasings.json").read_bytes()
    assert hashlib.sha256(raw).hexdigest() == FROZEN_SHA256, "hard_phrasings.json is frozen (issue 52)"
    data = file_data()
    assert "frozen" in data["frozen"].lower() and "never edited" in data["frozen"]
    assert set(data["parts"]) == set(ins.HARD_PARTS)


@pytest.mark.parametrize("env", ins.ENVS)
def test_four_classes_of_at_least_16_spread_evenly_over_valid_tasks(env):
    assert ins.hard_classes(env) == CLASSES[env]
    every = ins.hard_phrasings(env)
    assert {s.split for s in every} == {ins.HARD_PREFIX + k for k in CLASSES[env]}
    for s in every:
        assert ins.task(env, s.task_id).index == s.task_index
    for kind in CLASSES[env]:
        group = ins.hard_phrasings(env, kind=kind)
        assert len(group) >= 16 and all(s.split == ins.HARD_PREFIX + kind for s in group)
        per_task = Counter(s.task_id for s in group)
        assert set(per_task) == {t.id for t in ins.tasks(env)}, kind
        assert len(set(per_task.values())) == 1, (kind, per_task)


@pytest.mark.parametrize("env", ins.ENVS)
def test_parts_are_a_third_and_two_thirds_of_every_class_and_task(env):
    parts = {part: ins.hard_phrasings(env, part) for part in ins.HARD_PARTS}
    assert len(parts["selection"]) + len(parts["evaluation"]) == len(ins.hard_phrasings(env))
    assert not {s.text for s in parts["selection"]} & {s.text for s in parts["evaluation"]}
    for kind in CLASSES[env]:
        chosen = ins.hard_phrasings(env, "selection", kind)
        assert len(chosen) * 3 == len(ins.hard_phrasings(env, kind=kind)), kind
        if env == "babyai_gotolocal":  # one phrasing per task: a third of the colours, objects and held-out pairs
            goals = [ins.task(env, s.task_id).goal for s in chosen]
            assert sorted(c for c, _ in goals) == sorted({t.goal[0] for t in ins.tasks(env)})
            assert set(Counter(o for _, o in goals).values()) == {2}
            held_out = {s.task_id for s in ins.instructions(env, "test")}
            assert sum(s.task_id in held_out for s in chosen) == 2, kind
        else:  # a third of each task's phrasings
            every = Counter(s.task_id for s in ins.hard_phrasings(env, kind=kind))
            assert Counter(s.task_id for s in chosen) == Counter({t: n // 3 for t, n in every.items()}), kind
    if env == "babyai_gotolocal":  # over the classes, every task is in the selection part once or twice
        assert set(Counter(s.task_id for s in parts["selection"]).values()) <= {1, 2}
        assert {s.task_id for s in parts["selection"]} == {t.id for t in ins.tasks(env)}


def test_no_phrasing_is_a_paper_or_novel_instruction_or_repeated():
    seen: set[str] = set()
    for env in ins.ENVS:
        known = {norm(t) for t in ins.instruction_texts(env)}
        if env != "babyai_gotolocal":
            known |= {norm(s.text) for s in ins.novel_phrasings(env)}
        for s in ins.hard_phrasings(env):
            assert norm(s.text) not in known, s.text
            assert norm(s.text) not in seen, s.text
            seen.add(norm(s.text))


def test_clevr_inverse_names_the_goal_from_the_other_ball():
    goals = {(t.goal[0], t.goal[1], t.goal[2]): t.id for t in ins.tasks("clevr_robot")}
    relations = ins.clevr_relations()
    inverse = ins.hard_phrasings("clevr_robot", kind="inverse")
    for s in inverse:
        first, relation, second = ins.task("clevr_robot", s.task_id).goal
        named, word, other = parse_clevr(s.text)
        assert (named, other) == (second, first), s.text  # the colour order is reversed
        assert np.allclose(DIRECTION[word], -np.asarray(relations[relation])), s.text  # and the relation
        # read literally it is no goal of the env: only the symmetry makes it one
        assert (named, RELATION_OF[word], other) not in goals, s.text
        # a scene where the goal holds is a scene where the phrasing holds, in the env's own convention
        xy = {second: np.zeros(2), first: 0.2 * np.asarray(relations[relation])}
        assert relation_holds(xy[first], xy[second], relations[relation])
        assert relation_holds(xy[named], xy[other], DIRECTION[word]), s.text
        assert not relation_holds(xy[first], xy[second], DIRECTION[word]), s.text
    texts = {s.text: s.task_id for s in inverse}
    assert texts["Bring the blue ball in front of the red ball."] == "red_behind_blue"
    assert texts["Roll the red ball over to the blue ball's left."] == "blue_right_of_red"
    assert texts["Set the purple ball down behind the green ball."] == "green_in_front_of_purple"


@pytest.mark.parametrize("kind", ["rare_words", "terse"])
def test_clevr_direct_classes_keep_the_goal_order(kind):
    for s in ins.hard_phrasings("clevr_robot", kind=kind):
        named, word, other = parse_clevr(s.text)
        assert (named, RELATION_OF[word], other) == ins.task("clevr_robot", s.task_id).goal, s.text


def test_every_clevr_phrasing_names_just_its_two_balls():
    for s in ins.hard_phrasings("clevr_robot"):
        first, _, second = ins.task("clevr_robot", s.task_id).goal
        assert {CLEVR_COLOUR[w] for w in words(s.text) if w in CLEVR_COLOUR} == {first, second}, s.text


def kitchen_task_of(text: str) -> str:
    w = set(words(text))
    if w & {"kettle", "teapot", "teakettle"}:
        return "kettle"
    if w & {"cabinet", "cupboard", "slider", "sliding", "slide"}:
        return "slide_cabinet"
    if w & {"burner", "hob", "ring", "knob", "dial", "cooktop", "flame", "element"}:
        return "bottom_burner"
    light = {"light", "lights", "lamp", "switch", "dark", "darkness", "gloomy", "black", "see", "bright"}
    if w & (light | {"brightness", "brighten", "illuminate", "illumination", "unlit", "bulbs"}):
        return "light_switch"
    return "none"


def test_each_kitchen_phrasing_points_to_exactly_its_task():
    for s in ins.hard_phrasings("franka_kitchen"):
        assert kitchen_task_of(s.text) == s.task_id, s.text
        w = set(words(s.text))
        assert not (s.task_id == "bottom_burner" and w & {"left", "top", "upper"}), s.text  # the kettle's burner
        assert not (s.task_id == "kettle" and w & {"right", "bottom"}), s.text


BABYAI_OBJECT = {"ball": "ball", "sphere": "ball", "orb": "ball", "globe": "ball", "box": "box", "crate": "box"}
BABYAI_OBJECT |= {"chest": "box", "carton": "box", "key": "key", "latchkey": "key", "passkey": "key"}


def test_babyai_phrasings_name_their_mission_colour_and_object():
    colours = set(IDENTITY["babyai_gotolocal"])
    for s in ins.hard_phrasings("babyai_gotolocal"):
        w = [x.replace("gray", "grey") for x in words(s.text)]
        named = [x for x in w if x in colours], [BABYAI_OBJECT[x] for x in w if x in BABYAI_OBJECT]
        assert (named[0], named[1]) == ([s.task_id.split("_")[0]], [s.task_id.split("_")[1]]), s.text
    for s in ins.hard_phrasings("babyai_gotolocal", kind="new_verbs"):
        assert "go" not in words(s.text), s.text
    for s in ins.hard_phrasings("babyai_gotolocal", kind="word_order"):
        assert words(s.text)[0] != "go", s.text


@pytest.mark.parametrize("env", ins.ENVS)
def test_rare_words_share_no_verb_or_noun_with_the_train_instructions(env):
    train = {w for s in ins.instructions(env, "train") for w in words(s.text)} - STOP - IDENTITY[env]
    for s in ins.hard_phrasings(env, kind="rare_words"):
        assert not set(words(s.text)) & train, (s.text, set(words(s.text)) & train)


@pytest.mark.parametrize("env", ins.ENVS)
def test_terse_forms_are_shorter_than_any_train_instruction_of_their_task(env):
    for s in ins.hard_phrasings(env, kind="terse"):
        shortest = min(len(t.text.split()) for t in ins.instructions(env, "all", s.task_id))
        assert len(s.text.split()) <= min(6, shortest - 1), s.text


def test_filters_and_unknown_names():
    both = ins.hard_phrasings("clevr_robot", "evaluation", "terse")
    assert both == tuple(s for s in ins.hard_phrasings("clevr_robot", "evaluation") if s.split == "hard-terse")
    assert len(both) == 16
    with pytest.raises(ValueError, match="unknown env"):
        ins.hard_phrasings("atari")
    with pytest.raises(ValueError, match="unknown part"):
        ins.hard_phrasings("clevr_robot", "validation")
    with pytest.raises(ValueError, match="no hard class"):
        ins.hard_phrasings("babyai_gotolocal", kind="inverse")
    with pytest.raises(ValueError, match="unknown env"):
        ins.hard_classes("atari")
