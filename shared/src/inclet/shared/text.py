"""Instruction text normalisation, shared so that client and server agree on what is 'the same instruction'."""

import unicodedata

MAX_INSTRUCTION_CHARS = 2000


def normalise_instruction(text: str) -> str:
    """NFC, surrounding whitespace stripped, inner runs of whitespace collapsed to one space.

    Case and punctuation are kept: the LLM reads them, so they can change the vector.
    """
    return " ".join(unicodedata.normalize("NFC", text).split())
