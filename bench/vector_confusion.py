"""Which tasks a method's vectors confuse: 1-NN (cosine, train-standardised) of each test (or new-phrasing)
instruction among the train ones, from an experiment's vector table, as a confusion table by goal, and the
instructions placed wrong.

    .venv/bin/python bench/vector_confusion.py bench/results/clevr_fig3_1m/vectors/inclet-grounded-norp.npz
    .venv/bin/python bench/vector_confusion.py ... --components 16   # as a `vector_components=16` policy reads them
    .venv/bin/python bench/vector_confusion.py ... --split novel     # the new phrasings (`evaluate-vectors` tables)

For CLEVR-Robot each wrong neighbour is also named by what it gets wrong: a colour, or nothing but the order and
relation of the same two colours. The first line also gives the two train-only scores a configuration is chosen
on (leave-one-out and held-out phrasings), to compare with the test 1-NN they should predict.

A table is the trainer's `{instruction: vector}` JSON, or the `.npz` (`texts`, float32 `vectors`) that
bench/results keeps instead of the JSON for the tables its documents quote (`bench/README.md`).
"""

import argparse
from collections import Counter
from pathlib import Path

import numpy as np

from inclet.client.standardization import Standardization
from inclet.envs import instructions as ins
from inclet.trainer.runs.folder import read_json
from inclet.trainer.vectors.quality.scores import held_out_phrasing_accuracy, loo_accuracy, one_nn_labels


def clevr_mistake(truth: ins.Task, guess: ins.Task) -> str:
    """What a wrong neighbour gets wrong. CLEVR-Robot's 8 goals never share an ordered colour pair, so a wrong goal
    with the same two colours differs in their order and relation."""
    (a, _, b), (c, _, d) = truth.goal, guess.goal
    return "the same two colours" if {a, b} == {c, d} else "a colour"


def read_table(path: Path) -> dict[str, np.ndarray] | None:
    """The vector table at `path`, JSON or `.npz`; None where there is none."""
    if path.suffix != ".npz":
        return read_json(path)
    if not path.exists():
        return None
    with np.load(path) as data:
        return dict(zip(data["texts"].tolist(), data["vectors"], strict=True))


def table_env(table: Path) -> str:
    """The env of the experiment whose `vectors/` holds the table (`evaluate-vectors` keeps `vectors/<env>/`);
    CLEVR-Robot where neither says."""
    experiment = read_json(table.parent.parent / "experiment.json")
    if experiment is not None and isinstance(experiment.get("env"), str):
        return experiment["env"]
    return table.parent.name if table.parent.name in ins.ENVS else ins.CLEVR_ROBOT


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("table", type=Path, help="A vector table {instruction: vector}, .json or .npz.")
    parser.add_argument("--env", choices=ins.ENVS, help="Default: the env of the experiment the table is in.")
    parser.add_argument("--components", type=int, help="Score on the train vectors' first k principal axes (0: none).")
    parser.add_argument("--split", choices=("test", "novel"), default="test", help="The instructions to place.")
    args = parser.parse_args()
    table = read_table(args.table)
    if table is None:
        raise SystemExit(f"{args.table}: no such vector table")
    env = args.env or table_env(args.table)
    placed = ins.instructions(env, "test") if args.split == "test" else list(ins.novel_phrasings(env))
    sets = {"train": ins.instructions(env, "train"), "placed": placed}
    missing = [i.text for split in sets.values() for i in split if i.text not in table]
    if missing:
        raise SystemExit(f"{args.table} has no vector for {len(missing)} {env} instructions "
                         f"(first: {missing[0]!r}); is it another env's table? (--env)")  # fmt: skip
    vectors = {s: np.array([table[i.text] for i in sets[s]], dtype=np.float64) for s in sets}
    labels = {s: np.array([i.task_index for i in sets[s]]) for s in sets}
    scale = Standardization.fit(vectors["train"], components=args.components or None)
    train = scale(vectors["train"])
    guessed = one_nn_labels(train, labels["train"], scale(vectors["placed"]))
    tasks = ins.tasks(env)
    print(f"{args.table}: {args.split} 1-NN {np.mean(guessed == labels['placed']):.2f} "
          f"over {len(guessed)} instructions; "
          f"train leave-one-out {loo_accuracy(train, labels['train']):.2f}, "
          f"held-out phrasings {held_out_phrasing_accuracy(train, labels['train']):.2f}\n")  # fmt: skip
    print(f"| {args.split} goal | right | nearest train goals when wrong |")
    print("|---|---|---|")
    kinds: Counter[str] = Counter()
    for task in tasks:
        mine = guessed[labels["placed"] == task.index]
        wrong = Counter(tasks[g].id for g in mine if g != task.index)
        for g in mine[mine != task.index]:
            kinds[clevr_mistake(task, tasks[g]) if env == ins.CLEVR_ROBOT else "other task"] += 1
        print(f"| {task.id} | {np.sum(mine == task.index)}/{len(mine)} | "
              + (", ".join(f"{t} x{n}" for t, n in wrong.most_common()) or "-") + " |")  # fmt: skip
    print("\nwrong neighbours by what differs: " + (", ".join(f"{k} {n}" for k, n in kinds.most_common()) or "none"))
    for instruction, guess in zip(placed, guessed, strict=True):
        if guess != instruction.task_index:
            print(f"- {instruction.text!r} ({instruction.task_id}) -> {tasks[guess].id}")


if __name__ == "__main__":
    main()
