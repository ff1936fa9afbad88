"""The instruction sets a vector-quality evaluation encodes: an env's train, test and novel instructions."""

from inclet.envs.instructions import Instruction, instructions, novel_phrasings

SETS = ("train", "test", "novel")
EVAL_SETS = ("test", "novel")  # scored against the train set


def instruction_sets(env: str) -> dict[str, list[Instruction]]:
    return {"train": instructions(env, "train"), "test": instructions(env, "test"),
            "novel": list(novel_phrasings(env))}  # fmt: skip
