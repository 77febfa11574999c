"""docs/results.md's generated sections (experiments/results_doc.py): a report replaces its own section
and nothing else, a page without the section (or with two, or one left open) is refused naming the
file, and the committed page holds what the committed report files say."""

import json

import pytest

from aerorl.errors import FileFormatError
from experiments import results_doc as rd

CMD = "python -m experiments.some report"


def page(tmp_path, body="old figures\n", other="kept\n"):
    f = tmp_path / "results.md"
    f.write_text(f"# Results\n\nBefore.\n\n{rd.begin(CMD)}{body}{rd.END}\n\n"
                 f"{rd.begin('python -m experiments.other report')}{other}{rd.END}\nAfter.\n")
    return f


def test_a_report_replaces_its_own_section_and_keeps_every_other_byte(tmp_path):
    f = page(tmp_path)
    before = f.read_text()
    assert rd.splice(CMD, "new figures, 1/2\nand 3/4", f) is True
    after = f.read_text()
    assert rd.section(CMD, f) == "new figures, 1/2\nand 3/4\n"
    assert after == before.replace("old figures\n", "new figures, 1/2\nand 3/4\n")
    assert rd.section("python -m experiments.other report", f) == "kept\n"
    assert rd.splice(CMD, "new figures, 1/2\nand 3/4\n", f) is False and f.read_text() == after


@pytest.mark.parametrize("text, problem", [
    ("no section at all\n", "found 0"),
    (f"{rd.begin(CMD)}a\n{rd.END}\n{rd.begin(CMD)}b\n{rd.END}\n", "found 2"),
    (f"{rd.begin(CMD)}a section never closed\n", "not closed"),
    (f"{rd.begin(CMD)}closed mid-line {rd.END}\n", "not closed"),
    (f"{rd.begin(CMD)}open\n{rd.begin('python -m experiments.other report')}b\n{rd.END}\n", "not closed"),
])
def test_a_page_without_exactly_one_closed_section_is_refused_naming_it(tmp_path, text, problem):
    f = tmp_path / "results.md"
    f.write_text(text)
    with pytest.raises(FileFormatError) as err:
        rd.splice(CMD, "figures\n", f)
    assert str(f) in str(err.value) and problem in str(err.value) and CMD in str(err.value)
    assert f.read_text() == text  # nothing written


def test_a_paragraph_is_wrapped_at_the_pages_width_never_inside_a_word():
    words = [f"w{i}-{'x' * (i % 7)}" for i in range(80)] + ["https://example.org/" + "y" * 130]
    text = rd.paragraph("  ".join(words))
    lines = text.splitlines()
    assert text.endswith("\n") and text.split() == words
    assert all(len(x) <= rd.WIDTH for x in lines[:-1]) and lines[-1] == words[-1]  # a long word stays whole


def test_the_committed_page_holds_the_rows_and_the_transfer_pages_committed_figures():
    """The row's section is summary(cfd_row.json) and the transfer section is the paragraph transfer.md
    holds (both rewritten by their report; a hand edit, or a report not rerun, fails here)."""
    from experiments import cfd_row, transfer_page

    rec = json.loads((cfd_row.OUT / "cfd_row.json").read_text())
    assert rd.section(cfd_row.COMMAND) == cfd_row.summary(rec)
    scratch = rd.section(transfer_page.COMMAND)
    assert scratch.startswith("From scratch, ")
    assert f"\n{scratch}\n" in (transfer_page.OUT / transfer_page.PAGE).read_text()


def test_a_series_reads_as_prose():
    assert [rd.series(p) for p in ([], ["a"], ["a", "b"], ["a", "b", "c"])] == ["", "a", "a and b", "a, b and c"]
