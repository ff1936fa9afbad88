"""The InCLET prompt templates (paper App. A.3) and the parsing of imagined demonstrations."""

import re
from dataclasses import dataclass

# Bump whenever a template or the demo format changes: it is part of every cache key.
PROMPT_VERSION = "inclet-a3-v2"

GENERATION_TEMPLATE = (
    "I'll provide you with a task description. Please help me imagine a scenario and create both the initial "
    "state and terminal state for the task. Please help me generate 1 pair of initial state and terminal state "
    "for the task using the following format:\n"
    "Initial state: [your imagined initial state]\n"
    "Terminal state: [your imagined terminal state].\n"
    "The task is: {instruction}\n"
    "Please provide only one example in your response."
)

# The part of every generation prompt before the instruction (computed once by backends that cache it).
GENERATION_HEAD = GENERATION_TEMPLATE.split("{instruction}")[0]

EXTRACTION_PREFIX = (
    "There is a task: {instruction}. Based on the given examples, generate the corresponding terminal states "
    "for this task."
)

ARROW = "->"

# Tolerates markdown emphasis and case ("**Initial State:**"), as small models often add them.
_LABEL = r"[*_#\s]*{name}\s+state[*_\s]*:[*_\s]*"
_INITIAL = re.compile(_LABEL.format(name="initial"), re.IGNORECASE)
_TERMINAL = re.compile(_LABEL.format(name="terminal"), re.IGNORECASE)


@dataclass(frozen=True)
class DemoText:
    initial: str
    terminal: str
    parsed: bool


def generation_prompt(instruction: str) -> str:
    return GENERATION_TEMPLATE.format(instruction=instruction)


def _clean(text: str) -> str:
    """One line: demos are written one per line in the extraction prompt, so line breaks and arrows go."""
    text = text.replace(ARROW, "to").strip().strip("*_ ")
    return " ".join(text.split())


# The answer starts with this, written for the model, so that samples keep to the format instead of preambles.
RESPONSE_PREFIX = "Initial state:"


TERMINAL_LABEL = "Terminal state:"
# A runaway state is cut here (an initial state by writing the terminal label), so every sample is short and
# has both parts.
MAX_STATE_CHARS = 160


def guide_demo(completion: str) -> bool | str:
    """Keeps a sample to the two-line format (the generation `guide`): once the initial state's line is complete,
    the terminal label is written for the model; the sample stops when the terminal line is complete.

    Returns True to stop, a string to write next, False to keep sampling.
    """
    terminal = _TERMINAL.search(completion)
    if terminal is not None:
        line, newline, _ = completion[terminal.end() :].lstrip().partition("\n")
        return (bool(newline) and bool(line.strip())) or len(line) > MAX_STATE_CHARS
    initial = _INITIAL.match(completion)
    body = completion[initial.end() :] if initial else completion
    if len(body) > MAX_STATE_CHARS:
        return "\n" + TERMINAL_LABEL
    line, newline, _ = body.lstrip().partition("\n")
    if newline and line.strip():
        return TERMINAL_LABEL
    return False


def parse_demo(completion: str) -> DemoText | None:
    """(initial, terminal) from a completion that follows the format, else None."""
    initial = _INITIAL.search(completion)
    if initial is None:
        return None
    terminal = _TERMINAL.search(completion, initial.end())
    if terminal is None:
        return None
    init_text = _clean(completion[initial.end() : terminal.start()])
    terminal_text = _clean(completion[terminal.end() :].strip().split("\n", 1)[0])
    # Empty or template placeholders echoed back ("[your imagined initial state]") are not demonstrations.
    if not init_text or not terminal_text or "[your" in (init_text + terminal_text).lower():
        return None
    return DemoText(init_text, terminal_text, parsed=True)


def fallback_demo(completion: str) -> DemoText:
    """A demo from a completion that never parsed: its first sentence as the initial state, the rest terminal."""
    label = _INITIAL.match(completion)
    text = _clean(completion[label.end() :] if label else completion) or "nothing"
    parts = re.split(r"(?<=[.!?])\s+", text, maxsplit=1)
    initial = parts[0]
    terminal = parts[1] if len(parts) > 1 else parts[0]
    return DemoText(initial, terminal, parsed=False)


@dataclass(frozen=True)
class ExtractionText:
    """The extraction prompt and the character offset just past each demo's arrow."""

    text: str
    arrow_ends: list[int]


def extraction_text(instruction: str, demos: list[DemoText]) -> ExtractionText:
    """Task prefix first, then one `init-> terminal` line per demo.

    The prefix comes first so that the first arrow already sees the task (paper §3.2). The space after the arrow
    keeps '>' a token of its own: BPE vocabularies merge it with a following quote, '=' or '>' (e.g. `>"`).
    """
    text = EXTRACTION_PREFIX.format(instruction=instruction)
    arrow_ends = []
    for demo in demos:
        text += "\n" + demo.initial + ARROW
        arrow_ends.append(len(text))
        text += " " + demo.terminal
    return ExtractionText(text, arrow_ends)
