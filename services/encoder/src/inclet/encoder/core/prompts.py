"""The InCLET prompt templates (paper App. A.3) and the parsing of imagined demonstrations."""

import re
from dataclasses import dataclass

# Bump whenever a template or the demo format changes: it is part of every cache key.
PROMPT_VERSION = "inclet-a3-v3"

# The paper's generation prompt (App. A.3).
GENERATION_TEMPLATE = (
    "I'll provide you with a task description. Please help me imagine a scenario and create both the initial "
    "state and terminal state for the task. Please help me generate 1 pair of initial state and terminal state "
    "for the task using the following format:\n"
    "Initial state: [your imagined initial state]\n"
    "Terminal state: [your imagined terminal state].\n"
    "The task is: {instruction}\n"
    "Please provide only one example in your response."
)

_OBJECTS = (
    "Describe each state in one short sentence about the objects named in the task. Please help me generate 1 pair"
)
# Not the paper's: A.3 asking for short states about the task's objects (small models otherwise write stories).
OBJECTS_TEMPLATE = GENERATION_TEMPLATE.replace("Please help me generate 1 pair", _OBJECTS)
# Not the paper's: that, plus one worked example. Its task is unrelated because a 135M model copies the example.
EXAMPLE = ("Put the book on the top shelf", "The book lies on the desk and the top shelf is empty.",
           "The book stands on the top shelf.")  # fmt: skip
EXAMPLE_TEMPLATE = OBJECTS_TEMPLATE.replace(
    "The task is:",
    f'For example, for the task "{EXAMPLE[0]}" an answer is:\n'
    f"Initial state: {EXAMPLE[1]}\nTerminal state: {EXAMPLE[2]}\nThe task is:",
)

# style -> generation prompt template. "a3" is the paper's; "a3-restate" is A.3 with the instruction written
# again at the start of the answer (see `response_prefix`), right before the model imagines the states.
GENERATION_PROMPTS = {
    "a3": GENERATION_TEMPLATE,
    "a3-objects": OBJECTS_TEMPLATE,
    "a3-example": EXAMPLE_TEMPLATE,
    "a3-restate": GENERATION_TEMPLATE,
    "a3-objects-restate": OBJECTS_TEMPLATE,
    "a3-example-restate": EXAMPLE_TEMPLATE,
}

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


def generation_prompt(instruction: str, style: str = "a3") -> str:
    return GENERATION_PROMPTS[style].format(instruction=instruction)


def generation_head(style: str = "a3") -> str:
    """The part of a style's prompt before the instruction (computed once by backends that cache it)."""
    return GENERATION_PROMPTS[style].split("{instruction}")[0]


# Words that say nothing about which task is meant (politeness, question frames, articles).
_FILLER = frozenset(
    [
        "a",
        "an",
        "the",
        "and",
        "or",
        "of",
        "to",
        "in",
        "on",
        "at",
        "by",
        "for",
        "with",
        "into",
        "onto",
        "from",
        "up",
        "down",
        "off",
        "so",
        "that",
        "this",
        "these",
        "those",
        "it",
        "its",
        "is",
        "are",
        "be",
        "can",
        "could",
        "would",
        "will",
        "you",
        "your",
        "me",
        "my",
        "i",
        "we",
        "us",
        "please",
        "mind",
        "help",
        "want",
        "need",
        "let",
        "make",
        "sure",
        "there",
        "any",
        "some",
        "which",
        "what",
        "do",
        "does",
        "did",
    ]
)


def content_words(instruction: str) -> list[str]:
    """The instruction's words that say which task is meant, as written."""
    return [w for w in re.findall(r"[A-Za-z]+", instruction) if w.lower() not in _FILLER and len(w) > 2]


def task_words(instruction: str) -> frozenset[str]:
    """The instruction's content words, cut to a 4-letter stem so that 'turning' meets 'turned'."""
    return frozenset(w.lower()[:4] for w in content_words(instruction))


# Words of the worked example: a demo that only shares these with the instruction copied the example.
_EXAMPLE_WORDS = task_words(" ".join(EXAMPLE))


def mentions_task(demo: "DemoText", instruction: str) -> bool:
    """Whether a demo names at least one of the instruction's content words (in either state) that the prompt's
    worked example does not."""
    words = task_words(instruction) - _EXAMPLE_WORDS
    return not words.isdisjoint(task_words(demo.initial + " " + demo.terminal))


def _clean(text: str) -> str:
    """One line: demos are written one per line in the extraction prompt, so line breaks and arrows go."""
    text = text.replace(ARROW, "to").strip().strip("*_ ")
    return " ".join(text.split())


# The answer starts with this, written for the model, so that samples keep to the format instead of preambles.
RESPONSE_PREFIX = "Initial state:"


def response_prefix(instruction: str, style: str = "a3") -> str:
    """What the model's answer starts with: the label, after the instruction itself for the restating styles."""
    return f"Task: {instruction}\n{RESPONSE_PREFIX}" if style.endswith("-restate") else RESPONSE_PREFIX


TERMINAL_LABEL = "Terminal state:"
# A state is one line of at most this many tokens: a runaway state is cut there (an initial state by writing the
# terminal label), so every sample is short and has both parts.
MAX_STATE_TOKENS = 24


@dataclass(frozen=True)
class DemoGuide:
    """Keeps a sample to the two-line format (a backend's `Guide`): once the initial state's line is complete, or
    `max_line_tokens` long, the terminal label is written for the model; the sample stops when the terminal line
    is complete, or as long.

    Returns True to stop, a string to write next, False to keep sampling.
    """

    max_line_tokens: int = MAX_STATE_TOKENS

    def __call__(self, completion: str, sampled: int) -> bool | str:
        full = sampled >= self.max_line_tokens
        terminal = _TERMINAL.search(completion)
        if terminal is not None:
            line, newline, _ = completion[terminal.end() :].lstrip().partition("\n")
            return (bool(newline) and bool(line.strip())) or full
        initial = _INITIAL.search(completion)
        body = completion[initial.end() :] if initial else completion
        line, newline, _ = body.lstrip().partition("\n")
        if newline and line.strip():
            return TERMINAL_LABEL
        return "\n" + TERMINAL_LABEL if full else False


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


def terminal_span(completion: str) -> tuple[int, int] | None:
    """Where a completion's terminal state lies, as a (start, end) character span whose tokens are those ending in
    start+1..end: from its label to the end of that line (None: the completion does not parse)."""
    if parse_demo(completion) is None:
        return None
    initial = _INITIAL.search(completion)
    terminal = _TERMINAL.search(completion, initial.end())
    line_end = completion.find("\n", terminal.end())
    return terminal.end(), len(completion) if line_end < 0 else line_end


def counted_demos(demos: list[DemoText]) -> list[DemoText]:
    """The demos that counted (parsed, and on topic where asked); the fallbacks only when none did."""
    return [d for d in demos if d.parsed] or demos


def fallback_demo(completion: str) -> DemoText:
    """A demo from a completion that did not count: its own states when it parses (it was off-topic), else its
    first sentence as the initial state and the rest as the terminal one."""
    demo = parse_demo(completion)
    if demo is not None:
        return DemoText(demo.initial, demo.terminal, parsed=False)
    label = _INITIAL.search(completion)
    text = _clean(completion[label.end() :] if label else completion) or "nothing"
    parts = re.split(r"(?<=[.!?])\s+", text, maxsplit=1)
    initial = parts[0]
    terminal = parts[1] if len(parts) > 1 else parts[0]
    return DemoText(initial, terminal, parsed=False)


# Not the paper's: the restatement step (issue 52). Before imagining, the model says the instruction again in plain
# words, so that a wish, a terse form or an unusual verb may come back in the words the demos and the reader know.
RESTATEMENT_TEMPLATE = (
    "Say the following instruction again in plain, simple words, as one short sentence that names the objects and "
    "what should be true when it is done.\n"
    "The instruction is: {instruction}"
)
RESTATEMENT_PREFIX = "Plainly:"


def restatement_prompt(instruction: str) -> str:
    return RESTATEMENT_TEMPLATE.format(instruction=instruction)


def restatement_head() -> str:
    return RESTATEMENT_TEMPLATE.split("{instruction}")[0]


def _restated_line(completion: str) -> tuple[str, bool]:
    """A restatement's first line after its label, and whether that line is complete."""
    line, newline, _ = completion.removeprefix(RESTATEMENT_PREFIX).lstrip().partition("\n")
    return line, bool(newline)


@dataclass(frozen=True)
class RestatementGuide:
    """Keeps a restatement to one line (a backend's `Guide`): it stops once a non-empty line after the label is
    complete, or `max_line_tokens` long."""

    max_line_tokens: int = MAX_STATE_TOKENS

    def __call__(self, completion: str, sampled: int) -> bool:
        line, complete = _restated_line(completion)
        return (complete and bool(line.strip())) or sampled >= self.max_line_tokens


def parse_restatement(completion: str) -> str | None:
    """The restated instruction from a completion (its first line after the label), None when there is none or it
    echoes the template back."""
    text = _clean(_restated_line(completion)[0])
    if not text or "instruction" in text.lower() or not content_words(text):
        return None
    return text


@dataclass(frozen=True)
class ExtractionText:
    """The extraction prompt, the character offset just past each demo's arrow, each demo's terminal state as a
    (start, end) character span (its tokens are those ending in start+1..end), and the offset just past the
    instruction in the task prefix."""

    text: str
    arrow_ends: list[int]
    terminal_spans: list[tuple[int, int]]
    instruction_end: int


def extraction_text(instruction: str, demos: list[DemoText]) -> ExtractionText:
    """Task prefix first, then one `init-> terminal` line per demo.

    The prefix comes first so that the first arrow already sees the task (paper §3.2). The space after the arrow
    keeps '>' a token of its own: BPE vocabularies merge it with a following quote, '=' or '>' (e.g. `>"`).
    """
    text = EXTRACTION_PREFIX.format(instruction=instruction)
    instruction_end = EXTRACTION_PREFIX.index("{instruction}") + len(instruction)
    arrow_ends, spans = [], []
    for demo in demos:
        text += "\n" + demo.initial + ARROW
        arrow_ends.append(len(text))
        text += " " + demo.terminal
        spans.append((arrow_ends[-1], len(text)))
    return ExtractionText(text, arrow_ends, spans, instruction_end)
