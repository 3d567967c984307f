"""What an instruction names, read against the general lexicons: its colour word (a CSS colour name)
and the kind of thing (a noun the size lexicon sizes, singular or plural); either may be absent."""

from __future__ import annotations

from flightapp.lexicon.colours import colour_word
from flightapp.lexicon.sizes import size_word


def target_words(instruction: str) -> tuple[str | None, str | None]:
    """(colour, kind) of the first colour word and the first sized noun of an instruction."""
    return colour_word(instruction), size_word(instruction)
