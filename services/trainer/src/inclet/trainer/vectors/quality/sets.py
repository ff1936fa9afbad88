"""The instruction sets a vector-quality evaluation encodes: an env's train instructions, and the sets scored
against them: its test and novel instructions where it has them, and each class of one part of its frozen
"words don't give it away" split (`hard-<class>`)."""

from typing import Literal

from inclet.envs import instructions as ins
from inclet.envs.instructions import HARD_PARTS, Instruction

SETS = ("train", "test", "novel")  # the catalogue's own sets (those without the hard split), where an env has them
HardPart = Literal["selection", "evaluation", "none"]
HARD_PART_CHOICES: tuple[str, ...] = (*HARD_PARTS, "none")


def instruction_sets(env: str, hard_part: HardPart = "selection") -> dict[str, list[Instruction]]:
    """{set name: instructions}, `train` first. `hard_part`: which part of the hard split is scored (levers are
    chosen on `selection`; `evaluation` is read once per configuration); `none` leaves it out."""
    sets = {"train": ins.instructions(env, "train")}
    if test := ins.instructions(env, "test"):
        sets["test"] = test
    if ins.has_novel_phrasings(env):
        sets["novel"] = list(ins.novel_phrasings(env))
    if hard_part != "none":
        for kind in ins.hard_classes(env):
            phrasings = ins.hard_phrasings(env, hard_part, kind)
            sets[phrasings[0].split] = list(phrasings)
    return sets


def eval_sets(sets: dict[str, object]) -> list[str]:
    """The sets scored against the train set: every one but `train`, in order."""
    return [name for name in sets if name != "train"]
