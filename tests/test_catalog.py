"""The vocabulary and the instruction parser (paper Table 1)."""

import pytest

from labkit import catalog
from labkit.catalog import InstructionError, parse_instruction


def test_table1_sizes_and_ids_are_stable():
    assert len(catalog.ITEMS) == 50 and catalog.NUM_SEMANTIC_IDS == 52
    assert catalog.semantic_id(("red", "block")) == 2
    assert catalog.item_name(catalog.semantic_id(("pink", "pan"))) == "pink pan"
    assert catalog.item_name(0) == "background" and catalog.item_name(1) == "robot"
    ids = [catalog.semantic_id(i) for i in catalog.ITEMS]
    assert ids == list(range(2, 52))


def test_parse_the_papers_instruction():
    ins = parse_instruction("put the cyan star into the pink pan")
    assert ins.pick == ("cyan", "star") and ins.place == ("pink", "pan")
    assert ins.text == "put the cyan star into the pink pan"


def test_parse_forgives_case_spaces_and_period():
    ins = parse_instruction("  Put the RED l-shaped block   into the white box. ")
    assert ins.pick == ("red", "L-shaped block") and ins.place == ("white", "box")


@pytest.mark.parametrize(
    "text, words",
    [
        ("put the cyna star into the pink pan", ["'cyna'", "Did you mean 'cyan'", "red, blue, orange, cyan, purple"]),
        ("put the cyan stra into the pink pan", ["'stra'", "Did you mean 'star'", "block, L-shaped block"]),
        ("put the cyan star into the red pan", ["'red'", "green, pink, yellow, brown, white"]),
        ("put the cyan star into the pink bowel", ["'bowel'", "Did you mean 'bowl'", "bowl, frame, box, pallet, pan"]),
        ("put the pink pan into the cyan star", ["'pink'", "object color"]),
        ("put the cyan star into the pink", ["missing", "bowl, frame, box, pallet, pan"]),
        ("move the star", ["template", "put the {color} {object} into the {color} {container}"]),
        ("", ["template"]),
    ],
)
def test_bad_instructions_name_the_word_and_list_what_is_valid(text, words):
    with pytest.raises(InstructionError) as err:
        parse_instruction(text)
    for w in words:
        assert w in str(err.value)


def test_non_string_instruction():
    with pytest.raises(InstructionError, match="string"):
        parse_instruction(42)
