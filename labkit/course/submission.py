"""Gradescope autograder: what a submission holds, the notebook graded as each bundled one, and each answer.

Why this exists: students rename files, upload folders with editors' leftovers, copy cells, rename
a function or submit code that is not Python; each of those is a message and a score, not a
crashed grader. An answer is taken from the submitted cell with the exercise's nbgrader
``grade_id``, else from the last cell that defines the exercise's function; the rest of the
submitted notebook is never run (the instructor's cells are, :mod:`labkit.course.runner`).
"""

from __future__ import annotations

import ast
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import nbformat

from labkit.course.cells import recorded_role

__all__ = ["MAX_LISTED_FILES", "Answer", "answer", "submitted_files", "find_notebook", "read_cells"]

#: Files of a submission named in a message about a missing notebook.
MAX_LISTED_FILES = 20


@dataclass
class Answer:
    """What grading runs in an answer cell: the submission's code, or the stub (None), and why."""

    code: str | None
    notes: list[str] = field(default_factory=list)


def _parse(code: str) -> ast.Module:
    """``code`` as Python, IPython's syntax (``%magic``, ``!cmd``) included; SyntaxError if it is not."""
    try:
        # IPython comes with ipykernel; it turns a cell's magics into Python as the kernel would
        from IPython.core.inputtransformer2 import TransformerManager

        code = TransformerManager().transform_cell(code)
    except Exception:  # no IPython, or input its transformer refuses: the code as it is
        pass
    return ast.parse(code)


def _defined(body: Sequence[ast.stmt]) -> set[str]:
    """The names a module's top-level code binds (functions, classes, assignments, imports), in blocks too."""
    names: set[str] = set()
    for node in body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names |= {n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)}
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
        else:
            for block in ("body", "orelse", "finalbody", "handlers"):
                names |= _defined(getattr(node, block, []))
    return names


def _functions(code: str) -> list[str]:
    """The functions ``code`` defines at the top level, in order."""
    try:
        return [n.name for n in _parse(code).body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
    except SyntaxError:
        return []


def _defines(code: str, name: str) -> bool:
    """Whether ``code`` has a line that defines the function ``name`` (found without parsing: it may not parse)."""
    return re.search(rf"^(?:async\s+)?def\s+{re.escape(name)}\s*\(", code, re.MULTILINE) is not None


def answer(grade_id: str, instructor_code: str, submitted: list[Any]) -> Answer:
    """The submission's answer to ``grade_id``: its cell with that grade_id, else the last that defines it."""
    code_cells = [c for c in submitted if isinstance(c, Mapping) and c.get("cell_type") == "code"
                  and isinstance(c.get("source", ""), str)]
    tagged = [c for c in code_cells if recorded_role(c).get("grade_id") == grade_id]
    notes = []
    if len(tagged) > 1:
        notes.append(f"{len(tagged)} cells of your notebook are the answer cell of {grade_id} (a copied cell keeps "
                     "its nbgrader grade_id): the last one is graded")
    chosen = tagged[-1] if tagged else next((c for c in reversed(code_cells) if _defines(c.get("source", ""), grade_id)),
                                            None)
    if chosen is None:
        return Answer(None, notes + [f"no cell of your notebook defines {grade_id} (its answer cell is gone): "
                                     "graded as unanswered"])
    code = chosen.get("source", "")
    try:
        tree = _parse(code)
    except SyntaxError as error:
        return Answer(None, notes + [f"your answer cell of {grade_id} is not valid Python (line {error.lineno}: "
                                     f"{error.msg}): graded as unanswered"])
    missing = [name for name in _functions(instructor_code) if name not in _defined(tree.body)]
    if missing:
        has = [n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]
        said = f" (it defines {', '.join(has)})" if has else ""
        return Answer(None, notes + [f"your answer cell no longer defines {', '.join(missing)}{said}: the tests call "
                                     f"{missing[0]} by that name, so it is graded as unanswered; name it "
                                     f"{missing[0]} again"])
    return Answer(code, notes)


def submitted_files(folder: Path) -> list[Path]:
    """The files of a submission, editors' leftovers (``.ipynb_checkpoints``, ``__MACOSX``, dot files) left out."""
    if not folder.is_dir():
        return []
    return [p for p in sorted(folder.rglob("*")) if p.is_file()
            and not any(part.startswith(".") or part == "__MACOSX" for part in p.relative_to(folder).parts)]


def find_notebook(name: str, files: Sequence[Path], folder: Path, only_notebook: bool) -> tuple[Path | None, str]:
    """The submitted file graded as notebook ``name``, and a line saying which (or what was found instead)."""
    def shown(p: Path) -> str:
        return p.relative_to(folder).as_posix()

    exact = [p for p in files if p.name == name] or [p for p in files if p.name.casefold() == name.casefold()]
    if exact:
        chosen = min(exact, key=lambda p: (len(p.parts), str(p)))
        return chosen, f"{name}: graded {shown(chosen)}"
    notebooks = [p for p in files if p.suffix.lower() == ".ipynb"]
    number = name.split("_", 1)[0] + "_"
    alike = [p for p in notebooks if p.name.startswith(number)]
    if len(alike) == 1 or (only_notebook and len(notebooks) == 1):
        chosen = alike[0] if len(alike) == 1 else notebooks[0]
        return chosen, f"{name}: graded {shown(chosen)} (the only notebook of yours that can be it; name it {name})"
    listed = ", ".join(shown(p) for p in files[:MAX_LISTED_FILES]) + (" ..." if len(files) > MAX_LISTED_FILES else "")
    return None, (f"{name}: not in your submission (it has {listed or 'no files'}); upload the notebook under "
                  "this name")


def read_cells(path: Path) -> list[Any]:
    """A submitted notebook's cells; ValueError when it is no notebook."""
    try:
        nb = nbformat.read(path, as_version=4)
        cells = nb.get("cells")
    except Exception as error:  # not JSON, not a notebook, unreadable bytes, a folder
        raise ValueError(f"{type(error).__name__}") from None
    if not isinstance(cells, list):
        raise ValueError("it has no list of cells")
    return cells
