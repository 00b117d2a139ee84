"""Every sentence true: the notebooks' prose states no number its own run could contradict.

Why: a student reads a number in a markdown cell as a fact about what the cell beside it shows. A
number the run computes must come from the run (an output, or a formatted print), so it cannot go
stale when the notebook is re-executed. What a markdown cell may state with digits:

* the report's references (§3.3.1, Table 2, Figure 1, Algorithm 1, line 10, equations (1)–(3)), a
  citation's year, notebook numbers (which must exist), headings and list markers;
* names with digits in them (ResNet-18, fp32, all-MiniLM-L6-v2), equations ($…$), code (`…`);
* a **fact** the notebook declares in its metadata, ``metadata["labkit"]["prose_facts"]``: a
  phrase of its prose mapped to the Python expression (labkit's modules in scope) whose value is
  the number, or numbers, the phrase states; or to ``"report"`` for a number the report gives (the
  cell must cite the report). Each phrase must occur, each expression must give the phrase's numbers.

Spelled-out counts of things a run measures ("five evaluations", "seven notebooks") count as
numbers too. Besides: a notebook names only notebooks that exist and the right notebook count,
names only files that exist (or that the course writes: git-ignored paths), and no README, guide
or notebook points outside the repository. The report is cited by its title.
"""

from __future__ import annotations

import importlib
import math
import pkgutil
import re
import subprocess
from pathlib import Path

import nbformat
import pytest

import labkit

REPO = Path(__file__).resolve().parents[1]
SOLUTIONS = sorted((REPO / "solutions").glob("[0-9][0-9]_*.ipynb"))
STUDENT_COPIES = sorted((REPO / "notebooks").glob("[0-9][0-9]_*.ipynb"))
NOTEBOOK_NUMBERS = {path.name[:2] for path in SOLUTIONS}
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
#: The report the method comes from, cited by its title.
REPORT_TITLE = "Imitation Learning for Visual Robotic Manipulation"
#: The value of a fact quoted from the report rather than computed by labkit.
REPORT = "report"

NUMBER_WORDS = {"zero": 0, "two": 2, "three": 3, "four": 4, "five": 5, "six": 6, "seven": 7, "eight": 8,
                "nine": 9, "ten": 10, "eleven": 11, "twelve": 12, "fifteen": 15, "twenty": 20, "thirty": 30,
                "forty": 40, "fifty": 50, "hundred": 100, "thousand": 1000, "half": 0.5}
#: Nouns of what a run counts: a spelled-out number before one of them is a number like any other.
COUNTED = ("episodes?|epochs?|evaluations?|demonstrations?|demos?|seeds?|actions?|observations?|moves?|"
           "steps?|frames?|distractors?|objects?|containers?|items?|notebooks?|policies|policy|runs?|"
           "trainings?|minutes?|seconds?|hours?|cameras?|views?|instructions?|wordings?|failures?|"
           "successes|pixels?|transitions?|rows?|checkpoints?|percent|times")
_NUMBER_WORD = "|".join(NUMBER_WORDS)
SPELLED = re.compile(rf"\b({_NUMBER_WORD})\b(?:[\s-]+[\w-]+)?[\s-]+({COUNTED})\b", re.IGNORECASE)
DIGITS = re.compile(r"(?<![\w.\-/])\d+(?:,\d{3})*(?:\.\d+)?(?![\w/])")
_REF_NUMBER = r"\(?\d+(?:\.\d+)*[a-z]?\)?"
_REF_TAIL = rf"(?:\s*(?:–|-|,|and|or)\s*{_REF_NUMBER})*"
ALLOWED = [
    re.compile(rf"(?:§\s?|\b(?:[Ss]ections?|[Tt]ables?|[Ff]igures?|[Aa]lgorithms?|[Ll]ines?|[Ee]quations?)\s){_REF_NUMBER}{_REF_TAIL}"),
    re.compile(r"\b[Nn]otebooks?\s\d\d(?:\s*(?:–|-|,|and|or|to)\s*\d\d)*"),
    re.compile(r"\b(?:1[89]|20)\d\d\)"),  # a citation's year: (Ross, Gordon and Bagnell, 2011)
    re.compile(r"^\s*#{1,6}\s.*$", re.MULTILINE),  # headings: "# 04 · …", "## Exercise 2: …"
    re.compile(r"^\s*\d+\.\s", re.MULTILINE),  # numbered lists
]
NOTEBOOK_REFERENCE = re.compile(r"\b[Nn]otebooks?\s(\d\d)((?:\s*(?:–|-|,|and|or|to)\s*\d\d)*)")
NOTEBOOK_COUNT = re.compile(rf"\b(\d+|{_NUMBER_WORD})[ ]+(?:numbered[ ]+)?notebooks\b", re.IGNORECASE)
CITES_REPORT = re.compile(r"paper|report|§|Table \d|Figure \d|Algorithm \d|Section \d", re.IGNORECASE)
PATH = re.compile(r"(?<![\w/.-])((?:\.\./)*(?:data|docs|labkit|solutions|notebooks|tests|benchmarks|runs)/"
                  r"[\w./\-]*[\w/]|README\.md)")
#: Not files: a Gymnasium id (labkit/PutIn-v0), a pattern a sentence spells out (notebooks/NN_…).
PLACEHOLDER = re.compile(r"^labkit/[A-Z]\w*-v\d+$|NN|\{|\*")
OUTSIDE = re.compile(r"shared/seed|(?<![\w.])/work/|(?<![\w.])/tmp/[\w.-]+/|\.\./shared")


def strip_code(markdown: str) -> str:
    """The prose of a markdown cell: no fenced code, inline code, equations, link targets, HTML."""
    text = re.sub(r"```.*?```", " ", markdown, flags=re.DOTALL)
    text = re.sub(r"\$\$.*?\$\$", " ", text, flags=re.DOTALL)
    text = re.sub(r"(?<!\\)\$[^$\n]+\$", " ", text)
    text = re.sub(r"`[^`\n]*`", " ", text)
    text = re.sub(r"\]\([^)]*\)", "]", text)  # [text](target): the target is a path, checked apart
    return re.sub(r"<!--.*?-->|<[^>\n]+>", " ", text, flags=re.DOTALL)


def numbers_in(phrase: str) -> list[float]:
    """The numbers a phrase states, digits ("1,000", "82.5", "64×128") and words ("four"), in order."""
    found = []
    for match in re.finditer(rf"\d+(?:,\d{{3}})*(?:\.\d+)?|\b(?:{_NUMBER_WORD})\b", phrase, re.IGNORECASE):
        token = match.group(0).lower()
        found.append(float(NUMBER_WORDS[token]) if token in NUMBER_WORDS else float(token.replace(",", "")))
    return found


def flat(value) -> list[float]:
    if isinstance(value, (list, tuple)):
        return [number for part in value for number in flat(part)]
    return [float(value)]


def matches(stated: list[float], value: list[float], phrase: str) -> bool:
    """Whether the phrase's numbers are the value's, to the phrase's own precision."""
    if len(stated) != len(value):
        return False
    decimals = [len(m.group(1)) if m.group(1) else 0
                for m in re.finditer(rf"\d+(?:,\d{{3}})*(?:\.(\d+))?|\b(?:{_NUMBER_WORD})\b", phrase, re.IGNORECASE)]
    return all(math.isclose(s, round(v, d), abs_tol=10.0 ** -d / 2) for s, v, d in zip(stated, value, decimals))


#: labkit's command line: not in the facts' scope.
NOT_IN_SCOPE = {"__main__"}


def labkit_namespace() -> dict:
    """labkit's own modules by short name (``catalog``, ``tasks``, …) and ``cache`` (the notebooks'
    cache, :mod:`labkit.course.cache`), for the facts' expressions."""
    namespace = {"labkit": labkit, "math": math}
    for info in pkgutil.iter_modules(labkit.__path__):
        if info.name not in NOT_IN_SCOPE:
            namespace[info.name] = importlib.import_module(f"labkit.{info.name}")
    namespace["cache"] = importlib.import_module("labkit.course.cache")
    return namespace


def prose_facts(nb) -> dict[str, str]:
    return dict(nb.metadata.get("labkit", {}).get("prose_facts", {}))


GUIDE = REPO / "docs" / "instructors.md"
GLOSSARY_LINK = "../docs/glossary.md"


def measured_times(number: str) -> tuple[str, str]:
    """Notebook ``number``'s cold and warm times as the instructors' guide's table gives them ("87 s", "24 s")."""
    for line in GUIDE.read_text(encoding="utf-8").splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if len(cells) >= 3 and re.fullmatch(rf"{number} \D.*", cells[0]):
            cold, warm = (re.match(r"[\d.]+ (?:s|min)\b", cell) for cell in cells[1:3])
            assert cold and warm, f"docs/instructors.md: notebook {number}'s times {cells[1:3]} start with no time"
            return cold.group(0), warm.group(0)
    raise AssertionError(f"docs/instructors.md has no row of times for notebook {number}")


def markdown_cells(nb):
    return [(index, cell.source) for index, cell in enumerate(nb.cells) if cell.cell_type == "markdown"]


def unbacked_numbers(source: str, facts: dict[str, str]) -> list[str]:
    """Each number of a markdown cell's prose that no allowed context and no declared fact covers."""
    text = strip_code(source)
    for phrase in sorted(facts, key=len, reverse=True):
        text = text.replace(phrase, " ")
    for pattern in ALLOWED:
        text = pattern.sub(" ", text)
    found = []
    for pattern in (DIGITS, SPELLED):
        for match in pattern.finditer(text):
            start, end = max(0, match.start() - 40), min(len(text), match.end() + 30)
            found.append(" ".join(text[start:end].split()))
    return found


@pytest.mark.parametrize("path", SOLUTIONS, ids=lambda p: p.stem)
def test_the_first_cell_gives_the_measured_times_and_links_the_glossary(path):
    first = nbformat.read(path, as_version=4).cells[0]
    assert first.cell_type == "markdown"
    cold, warm = measured_times(path.name[:2])
    for stated in (f"{cold} cold", f"{warm} warm"):
        assert stated in first.source, f"{path.name}: the first cell should say {stated!r} (docs/instructors.md)"
    assert f"]({GLOSSARY_LINK})" in first.source, f"{path.name}: the first cell should link {GLOSSARY_LINK}"


@pytest.mark.parametrize("path", SOLUTIONS, ids=lambda p: p.stem)
def test_every_number_in_the_prose_is_the_runs_or_a_checked_fact(path):
    nb = nbformat.read(path, as_version=4)
    facts = prose_facts(nb)
    cold, warm = measured_times(path.name[:2])
    problems = [f"cell {index}: …{context}…" for index, source in markdown_cells(nb)
                for context in unbacked_numbers(
                    source.replace(f"{cold} cold", " ").replace(f"{warm} warm", " ") if index == 0 else source,
                    facts)]
    assert not problems, (
        f"{path.name}: numbers in markdown that the run may contradict. Print them from the run, or declare "
        f"each in metadata['labkit']['prose_facts'] with the expression that computes it:\n" + "\n".join(problems))


@pytest.mark.parametrize("path", SOLUTIONS, ids=lambda p: p.stem)
def test_each_declared_fact_is_in_the_prose_and_true(path):
    nb = nbformat.read(path, as_version=4)
    cells = [strip_code(source) for _, source in markdown_cells(nb)]
    namespace = labkit_namespace()
    for phrase, expression in prose_facts(nb).items():
        holding = [cell for cell in cells if phrase in cell]
        assert holding, f"{path.name}: the declared fact {phrase!r} is in no markdown cell's prose"
        stated = numbers_in(phrase)
        assert stated, f"{path.name}: the declared fact {phrase!r} states no number"
        if expression == REPORT:
            assert all(CITES_REPORT.search(cell) for cell in holding), \
                f"{path.name}: {phrase!r} is the report's, but its cell does not cite the report"
            continue
        value = flat(eval(expression, dict(namespace)))  # noqa: S307 - the course's own metadata
        assert matches(stated, value, phrase), f"{path.name}: {phrase!r} states {stated}, {expression} is {value}"


@pytest.mark.parametrize("path", SOLUTIONS + STUDENT_COPIES, ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_a_notebook_names_only_notebooks_that_exist_and_their_true_count(path):
    nb = nbformat.read(path, as_version=4)
    for index, source in markdown_cells(nb):
        text = strip_code(source)
        for match in NOTEBOOK_REFERENCE.finditer(text):
            for number in [match.group(1), *re.findall(r"\d\d", match.group(2))]:
                assert number in NOTEBOOK_NUMBERS, f"{path.name} cell {index}: {match.group(0)!r}: no notebook {number}"
        for match in NOTEBOOK_COUNT.finditer(text):
            stated = numbers_in(match.group(1))[0]
            assert stated == len(SOLUTIONS), \
                f"{path.name} cell {index}: {match.group(0)!r}, but the course has {len(SOLUTIONS)} notebooks"


def ignored_by_git(relative: str) -> bool:
    done = subprocess.run(["git", "check-ignore", "--no-index", "-q", relative], cwd=REPO)
    return done.returncode == 0


def paths_named(text: str, folder: Path) -> list[tuple[str, Path]]:
    named = []
    for match in PATH.finditer(text):
        token = match.group(1).rstrip(".")
        if PLACEHOLDER.search(token):
            continue
        base = folder if token.startswith("..") else REPO
        named.append((token, (base / token).resolve()))
    return named


def documents():
    for path in DOCS:
        yield path, path.read_text(encoding="utf-8")
    for path in SOLUTIONS + STUDENT_COPIES:
        nb = nbformat.read(path, as_version=4)
        yield path, "\n".join(source for _, source in markdown_cells(nb))


@pytest.mark.parametrize("path,text", list(documents()), ids=lambda v: v.name if isinstance(v, Path) else "")
def test_named_files_exist_or_are_what_the_course_writes(path, text):
    for token, target in paths_named(text, path.parent):
        assert target.is_relative_to(REPO), f"{path.relative_to(REPO)}: {token!r} is outside the repository"
        relative = target.relative_to(REPO).as_posix()
        assert target.exists() or ignored_by_git(relative), \
            f"{path.relative_to(REPO)}: names {token!r}, which neither exists nor is a path the course writes"


@pytest.mark.parametrize("path", DOCS + SOLUTIONS + STUDENT_COPIES, ids=lambda p: str(p.relative_to(REPO)))
def test_nothing_points_outside_the_repository(path):
    text = path.read_text(encoding="utf-8")
    found = sorted({match.group(0) for match in OUTSIDE.finditer(text)})
    assert not found, f"{path.relative_to(REPO)} points outside the repository: {found}"


def test_the_report_is_cited_by_its_title():
    assert REPORT_TITLE in " ".join((REPO / "README.md").read_text(encoding="utf-8").split())
    for path in SOLUTIONS:
        nb = nbformat.read(path, as_version=4)
        text = " ".join(" ".join(strip_code(source).split()) for _, source in markdown_cells(nb))  # a title may wrap
        if re.search(r"\b(?:paper|report)\b", text):
            assert REPORT_TITLE in text, f"{path.name} cites the report but never by its title"


# The rules themselves, on constructed prose.

def test_unbacked_numbers_are_found_and_allowed_contexts_are_not():
    assert unbacked_numbers("The fast recipe trains 5 epochs.", {})
    assert unbacked_numbers("Five evaluations are too few.", {})
    assert unbacked_numbers("ours succeeds in 98 % of episodes", {})
    assert not unbacked_numbers("As the paper's §3.3.1 and Table 2 say, see notebook 05 and notebooks 04–06.", {})
    assert not unbacked_numbers("A ResNet-18 in fp32 with all-MiniLM-L6-v2, $F = [I; M']$, `seed=7`.", {})
    assert not unbacked_numbers("## Exercise 2: the loss\n\n1. **crowded tables**", {})
    assert not unbacked_numbers("up to four distractors", {"four distractors": "tasks.MAX_DISTRACTORS"})
    assert not unbacked_numbers("DAgger (Ross, Gordon and Bagnell, 2011) fixes it", {})


def test_a_fact_must_state_the_value_of_its_expression():
    assert matches(numbers_in("four distractors"), [4.0], "four distractors")
    assert not matches(numbers_in("five distractors"), [4.0], "five distractors")
    assert matches(numbers_in("82.5 %"), [82.5], "82.5 %")
    assert matches(numbers_in("64×128 pixels"), [64.0, 128.0], "64×128 pixels")
    assert not matches(numbers_in("64×128 pixels"), [128.0, 256.0], "64×128 pixels")
    assert matches(numbers_in("1,000 demonstrations"), [1000.0], "1,000 demonstrations")


def test_wrong_notebook_counts_and_numbers_are_caught():
    assert NOTEBOOK_COUNT.search("Over seven notebooks you build")
    assert numbers_in(NOTEBOOK_COUNT.search("Over seven notebooks").group(1)) == [7.0]
    assert NOTEBOOK_REFERENCE.search("as notebook 42 shows").group(1) == "42"
    assert "42" not in NOTEBOOK_NUMBERS


def test_paths_outside_the_repository_are_caught():
    assert OUTSIDE.search("the report in `shared/seed/paper.txt`")
    assert OUTSIDE.search("saved to /work/main/data")
    assert not OUTSIDE.search("`data/results/table2.json`, ../docs/glossary.md")
    (token, target), = paths_named("[guide](../docs/instructors.md)", REPO / "notebooks")
    assert target == REPO / "docs" / "instructors.md"
