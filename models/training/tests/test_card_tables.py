"""The model card's result tables are the shipped evaluation files' figures, row for row."""
import os

import pytest

import card_tables

MODELS_DIR = os.path.dirname(card_tables.EVAL)
CARD = os.path.join(MODELS_DIR, "README.md")
README = os.path.join(os.path.dirname(MODELS_DIR), "README.md")


@pytest.mark.parametrize("table,document", [("conditions", CARD), ("step", CARD), ("rotations", CARD),
                                            ("per-model", CARD), ("readme", README), ("readme-rotations", README)])
def test_document_rows_are_the_files_rows(table, document, capsys):
    card_tables.main([table])
    rows = capsys.readouterr().out.splitlines()[2:]
    with open(document) as fh:
        text = set(fh.read().splitlines())
    assert rows, table
    missing = [r for r in rows if r not in text]
    assert not missing, (f"{os.path.relpath(document, os.path.dirname(MODELS_DIR))} lacks these rows of "
                         f"`card_tables.py {table}`:\n" + "\n".join(missing))


def test_previous_pairs_old_and_new(capsys):
    card_tables.main(["previous", "--previous", card_tables.EVAL])
    rows = capsys.readouterr().out.splitlines()[2:]
    assert rows
    clean = rows[0].split(" | ")[1]
    old, new = clean.split(" → ")
    assert old == new  # the shipped files against themselves
