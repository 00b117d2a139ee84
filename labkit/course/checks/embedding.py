"""Checks of notebook 04, ``04_object_embeddings.ipynb``: object embeddings (§3.3.1), stage module :mod:`labkit.embedding`.

The reference functions a student replaces, each with its check (the last two live in :mod:`labkit.policy`):

- :func:`labkit.embedding.aligned_input` (F = [I; M']: the image and its embedded masks): :func:`check_aligned_input`
- :func:`labkit.policy.normalize_pos` (positions in workspace units): :func:`check_normalize_pos`
- :func:`labkit.policy.bc_loss` (the loss of equations (1)-(3)): :func:`check_bc_loss`
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from labkit.course.checks.common import CheckFailed, TENSOR_ATOL, answer_values, call_answer, passed, fmt, time_limit
from labkit.course.checks.kinds import WrongKind, not_finite, numbers
from labkit.env import WORKSPACE_M

__all__ = ["check_aligned_input", "check_normalize_pos", "check_bc_loss", "grade_bins"]


@time_limit()
def check_aligned_input(fn: Callable[..., Any]) -> None:
    """Check ``fn(rgb, masks, table) -> F = [I; M']`` on small made-up images, with and without a table.

    The reference is :func:`labkit.embedding.aligned_input`.
    """
    # torch when a check runs: the checks of notebooks 01-03 import without it
    import torch

    from labkit.embedding import ObjectEmbedding, aligned_input

    generator = torch.Generator().manual_seed(0)
    torch_state = torch.random.get_rng_state()
    torch.manual_seed(0)
    table = ObjectEmbedding(num_ids=5, dim=3)
    torch.random.set_rng_state(torch_state)  # the student's own random numbers stay as they were
    height, width = 2, 3  # unequal, so that swapped axes show
    # (the input in words, RGB shape without the channel axis)
    shapes = [("a batch of 2 images, (B, H, W, 3)", (2, height, width)),
              ("a batch of 2 stacks of 4 frames, (B, n, H, W, 3)", (2, 4, height, width))]
    cases = 0
    for what, lead in shapes:
        rgb = torch.randint(0, 256, (*lead, 3), dtype=torch.uint8, generator=generator)
        masks = torch.randint(0, 5, lead, dtype=torch.uint8, generator=generator)
        for with_table in (True, False):
            name = f"{what} {'with' if with_table else 'without'} an embedding table (D = 3)"
            with torch.no_grad():
                got = call_answer("aligned_input", fn, rgb.clone(), masks.clone() if with_table else None,
                            table if with_table else None, on=f"for {name}")
                want = aligned_input(rgb, masks if with_table else None, table if with_table else None)
            if not isinstance(got, torch.Tensor):
                raise CheckFailed(f"aligned_input returned {type(got).__name__} for {name}; return a tensor")
            if not got.dtype.is_floating_point:
                raise CheckFailed(f"aligned_input returned dtype {got.dtype} for {name}; F holds floats "
                                  "(the RGB part scaled to [0, 1])")
            if tuple(got.shape) != tuple(want.shape):
                expected = "(..., 3 + D, H, W)" if with_table else "(..., 3, H, W)"
                raise CheckFailed(f"aligned_input returned shape {tuple(got.shape)} for {name} of shape "
                                  f"{tuple(rgb.shape)}; F is {expected}: every leading axis kept, the channels "
                                  "moved in front of H and W")
            values = answer_values("aligned_input", got, f"for {name}",
                             "F holds the RGB numbers scaled to [0, 1], then the table's vectors")
            if torch.allclose(values, want, atol=TENSOR_ATOL):
                cases += 1
                continue
            image, want_image = values[..., :3, :, :], want[..., :3, :, :]
            if with_table and torch.allclose(values[..., -3:, :, :], want_image, atol=TENSOR_ATOL):
                mistake = "the embedding channels come first; F = [I; M'] puts the 3 RGB channels first"
            elif torch.allclose(image, want_image * 255.0, atol=1e-3):
                mistake = f"its RGB channels go up to {float(image.max()):.0f}: scale the uint8 image to [0, 1]"
            elif not torch.allclose(image, want[..., :3, :, :], atol=TENSOR_ATOL):
                mistake = ("its RGB channels hold other numbers than the image's: move the channel axis "
                           "(the last) in front of H and W without mixing pixels up")
            else:
                mistake = "its embedding channels are not the table's vectors of the mask's ids"
            raise CheckFailed(f"aligned_input is wrong for {name}: {mistake}.")
    return passed("aligned_input", cases)


@time_limit()
def check_normalize_pos(fn: Callable[[Any], Any]) -> None:
    """Check ``fn(pos_m) -> workspace units``: each workspace axis [low, high] mapped onto [-1, 1].

    The reference is :func:`labkit.policy.normalize_pos`.
    """
    # torch when a check runs: the checks of notebooks 01-03 import without it
    import torch

    from labkit.policy import normalize_pos

    low, high = WORKSPACE_M[:, 0], WORKSPACE_M[:, 1]
    generator = torch.Generator().manual_seed(1)
    span = torch.tensor(high - low, dtype=torch.float32)
    cases = [
        ("the workspace's low corner", torch.tensor(low, dtype=torch.float32)),
        ("the workspace's high corner", torch.tensor(high, dtype=torch.float32)),
        ("the workspace's centre", torch.tensor((low + high) / 2, dtype=torch.float32)),
        ("a batch of 5 positions, shape (5, 3)",
         torch.tensor(low, dtype=torch.float32) + torch.rand(5, 3, generator=generator) * span),
    ]
    for where, pos in cases:
        on = f"{where} {fmt(pos) if pos.dim() == 1 else ''}".strip()
        got = call_answer("normalize_pos", fn, pos.clone(), on=f"for {on}")
        want = normalize_pos(pos)
        if not isinstance(got, torch.Tensor) or tuple(got.shape) != tuple(pos.shape):
            shape = tuple(got.shape) if isinstance(got, torch.Tensor) else type(got).__name__
            raise CheckFailed(f"normalize_pos returned {shape} for {on}; return a tensor of the input's "
                              "shape, one number per coordinate")
        if not got.dtype.is_floating_point:
            raise CheckFailed(f"normalize_pos returned dtype {got.dtype} for {on}; workspace units are fractions "
                              "between -1 and 1: keep the dtype of pos_m")
        got = answer_values("normalize_pos", got, f"for {on}", "one number in [-1, 1] per coordinate")
        if torch.allclose(got, want, atol=TENSOR_ATOL):
            continue
        if torch.allclose(got, (want + 1) / 2, atol=TENSOR_ATOL):
            mistake = "it maps the workspace onto [0, 1]; the units run from -1 to 1"
        else:
            mistake = (f"each axis's low end {fmt(low)} m must map to -1 and its high end {fmt(high)} m "
                       "to 1, linearly in between")
        raise CheckFailed(f"normalize_pos returned {fmt(got)} for {on}: {mistake}.")
    return passed("normalize_pos", len(cases))


#: What each term of the loss is, by the paper's equation (feedback for a wrong term).
BC_LOSS_EQUATIONS = {"pos": "(1): the mean over x, y, z of the squared differences (the 1/3)",
                     "rot": "(2): the mean over the 4 quaternion numbers of the squared differences (the 1/4)",
                     "release": "(3): the squared difference of the release flags"}


@time_limit()
def check_bc_loss(fn: Callable[..., Any]) -> None:
    """Check ``fn(pred, target, weights) -> (total, {"pos", "rot", "release"})``, equations (1)–(3).

    The reference is :func:`labkit.policy.bc_loss`.
    """
    from labkit.policy import bc_loss  # torch when the check runs: the checks of notebooks 01-03 import without it

    cases = _bc_loss_cases()
    for situation, p, t, weights in cases:
        p = {k: v.clone().requires_grad_(True) for k, v in p.items()}
        result = call_answer("bc_loss", fn, p, {k: v.clone() for k, v in t.items()}, weights, on=f"for {situation}")
        want_total, want_terms = bc_loss({k: v.detach() for k, v in p.items()}, t, weights)
        total, got_terms = _bc_loss_answer(result, situation)
        for key, got in got_terms.items():
            _check_bc_loss_term(key, got, want_terms[key], t, situation)
        _check_bc_loss_total(total, want_total, p, situation)
    return passed("bc_loss", len(cases))


#: The batch size of :func:`check_bc_loss`'s cases.
BC_LOSS_BATCH = 5


def _bc_loss_cases() -> list[tuple[str, dict, dict, tuple[float, float, float]]]:
    """``(situation, prediction, target, weights)`` of each case: seeded random tensors of a batch of 5."""
    import torch  # torch when a check runs: the checks of notebooks 01-03 import without it

    generator = torch.Generator().manual_seed(2)
    batch = BC_LOSS_BATCH

    def draw(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=generator)

    target = {"pos": draw(batch, 3), "rot": draw(batch, 4), "release": (draw(batch) > 0).float()}
    pred = {"pos": draw(batch, 3), "rot": draw(batch, 4), "release": draw(batch)}
    column = dict(target, release=target["release"].reshape(batch, 1))  # as a DemoDataset batch holds it
    return [("a batch of 5, equal weights", pred, target, (1.0, 1.0, 1.0)),
            ("a batch of 5, weights (2, 0.5, 3)", pred, target, (2.0, 0.5, 3.0)),
            ("a batch of 5 whose target release has shape (5, 1) and prediction shape (5,)",
             pred, column, (1.0, 1.0, 1.0))]


def _bc_loss_answer(result: Any, situation: str) -> tuple[Any, dict[str, Any]]:
    """``(total, {"pos", "rot", "release"})`` of an answer; feedback if it is not that shape."""
    keys = ("pos", "rot", "release")
    if not (isinstance(result, (tuple, list)) and len(result) == 2 and isinstance(result[1], dict)
            and all(key in result[1] for key in keys)):
        raise CheckFailed(f"bc_loss returned {type(result).__name__} for {situation}; return (total, terms) "
                          "with terms a dict of the 'pos', 'rot' and 'release' losses")
    total, terms = result
    return total, {key: terms[key] for key in keys}


def _check_bc_loss_term(key: str, got: Any, want: Any, target: dict, situation: str) -> None:
    """One term is one number equal to the reference's; else the common mistake that explains it."""
    import torch  # torch when a check runs: the checks of notebooks 01-03 import without it

    try:
        values = numbers(got)
    except WrongKind as wrong:
        raise CheckFailed(f"the {key} term of bc_loss for {situation} is {wrong}; each term is one number, "
                          "averaged over the batch") from None
    if values.size != 1:
        raise CheckFailed(f"the {key} term of bc_loss for {situation} has shape {tuple(values.shape)}; "
                          "each term is one number, averaged over the batch")
    problem = not_finite(values)
    if problem:
        raise CheckFailed(f"the {key} term of bc_loss for {situation} is {problem}; each term is one number, "
                          "averaged over the batch")
    got = torch.tensor(values.reshape(()), dtype=torch.float32)
    if torch.allclose(got, want, atol=TENSOR_ATOL):
        return
    mistake = _bc_loss_term_mistake(key, float(got.reshape(())), float(want), target)
    raise CheckFailed(f"the {key} term of bc_loss for {situation} is wrong: {mistake}. Equation "
                      f"{BC_LOSS_EQUATIONS[key]}, averaged over the batch.")


def _bc_loss_term_mistake(key: str, got: float, want: float, target: dict) -> str:
    """Which common mistake gives ``got`` instead of ``want`` for the ``key`` term."""
    width = {"pos": 3, "rot": 4, "release": 1}[key]
    ratio = got / want if want else float("inf")
    if width > 1 and abs(ratio - width) < 1e-4:
        return f"it sums the {width} squared differences instead of averaging them"
    if abs(ratio - BC_LOSS_BATCH) < 1e-4:
        return "it sums over the batch instead of averaging"
    if abs(got ** 2 - want) < TENSOR_ATOL:
        return "it takes a square root: the L2 loss here is the squared error itself"
    if key == "release" and target["release"].dim() == 2:
        return ("a (5, 1) target minus a (5,) prediction broadcasts to (5, 5): flatten both "
                "release tensors first")
    return "it is not what the equation says"


def _check_bc_loss_total(total: Any, want_total: Any, pred: dict, situation: str) -> None:
    """The total is the weighted sum of the terms, one number that carries a gradient back to the prediction."""
    import torch  # torch when a check runs: the checks of notebooks 01-03 import without it

    try:
        values = numbers(total)
    except WrongKind as wrong:
        raise CheckFailed(f"bc_loss's total for {situation} is {wrong}; the total is one number, the weighted "
                          "sum of the three terms") from None
    if values.size != 1 or not torch.allclose(torch.tensor(values.reshape(()), dtype=torch.float32), want_total,
                                              atol=TENSOR_ATOL):
        raise CheckFailed(f"bc_loss's total for {situation} is wrong although its three terms are right: "
                          "the loss is the weighted sum w_pos·L_pos + w_rot·L_rot + w_release·L_release")
    if not _reaches(total, list(pred.values())):
        raise CheckFailed(f"bc_loss's total for {situation} carries no gradient: compute it with torch "
                          "operations on the prediction (no .item(), no numpy), so training can "
                          "backpropagate through it")


def _reaches(total: Any, inputs: list) -> bool:
    """Whether ``total``'s gradient reaches every one of ``inputs`` (the prediction's tensors)."""
    import torch  # torch when a check runs: the checks of notebooks 01-03 import without it

    if not isinstance(total, torch.Tensor) or not total.requires_grad or total.grad_fn is None:
        return False
    try:
        grads = torch.autograd.grad(total.reshape(()), inputs, allow_unused=True, retain_graph=True)
    except RuntimeError:  # a graph cut or freed by the answer
        return False
    return all(g is not None for g in grads)


#: Bins per axis the homework's hidden test asks about (the notebook's are 8, 32, 128 and 512).
GRADE_BINS = (3, 10, 100)


def _grade_units() -> Any:
    """Workspace units the hidden test bins: both ends, every bin edge of :data:`GRADE_BINS` and its
    neighbours, and seeded random points, in a (rows, 3) float32 tensor as the notebook's positions are."""
    import torch  # when the test runs: the checks of notebooks 01-03 import without it

    edges = [-1.0 + 2.0 * k / bins for bins in GRADE_BINS for k in range(bins + 1)]
    near = [e + d for e in edges for d in (-1e-4, 0.0, 1e-4) if -1.0 <= e + d <= 1.0]
    points = torch.tensor(near + [-1.0, 1.0], dtype=torch.float32)
    spread = torch.rand(299, generator=torch.Generator().manual_seed(4004)) * 2 - 1
    values = torch.cat([points, spread])
    return values[: len(values) // 3 * 3].reshape(-1, 3)


@time_limit()
def grade_bins(to_bins: Callable[[Any, int], Any], from_bins: Callable[[Any, int], Any]) -> None:
    """Grade ``to_bins(units, bins)`` and ``from_bins(index, bins)`` (notebook 04's homework, hidden test).

    The reference, computed here: bin k of ``bins`` covers units [-1 + 2k/bins, -1 + 2(k+1)/bins), the
    top value 1 in the last bin, so ``to_bins`` is the floor of the shifted and scaled units, kept in
    0 … bins - 1, and ``from_bins`` the bin's centre. Inputs the notebook does not use: bin counts
    :data:`GRADE_BINS`, every bin edge and its neighbours, and seeded random units. Raises
    :class:`CheckFailed` naming what is wrong; prints nothing.
    """
    import torch  # when the test runs: the checks of notebooks 01-03 import without it

    units = _grade_units()
    for bins in GRADE_BINS:
        on = f"for bins={bins}"
        want = torch.floor((units.double() + 1.0) / 2.0 * bins).long().clamp(0, bins - 1)
        got = call_answer("to_bins", to_bins, units.clone(), bins, on=on)
        if not isinstance(got, torch.Tensor) or got.shape != units.shape:
            raise CheckFailed(f"to_bins returned {type(got).__name__} {on}; return a tensor of bin indices, one "
                              "per unit, of the units' shape")
        if got.is_floating_point():
            raise CheckFailed(f"to_bins returned {got.dtype} values {on}; a bin index is an integer (.long())")
        if int(got.max()) >= bins:
            raise CheckFailed(f"to_bins is wrong {on}: the top value 1 gets index bins, one past the last bin: keep "
                              "it in the last bin.")
        if int(got.min()) < 0:
            raise CheckFailed(f"to_bins is wrong {on}: some units get a negative index: -1 is the first bin's lower "
                              "edge.")
        wrong = got.long() != want
        # a unit on a bin edge may round either way in float32: only a unit clear of every edge must match
        edge = ((units.double() + 1.0) / 2.0 * bins - torch.round((units.double() + 1.0) / 2.0 * bins)).abs() < 1e-5
        wrong &= ~edge | (got.long() - want).abs().gt(1)
        if bool(wrong.any()):
            raise CheckFailed(f"to_bins is wrong {on}: a unit lies in bin k when it is at least k bins' widths above "
                              "-1 and less than k + 1 (round down, never to the nearest).")
        index = torch.arange(bins)
        centres = (index.double() + 0.5) / bins * 2.0 - 1.0
        back = call_answer("from_bins", from_bins, index.clone(), bins, on=on)
        if not isinstance(back, torch.Tensor) or back.shape != index.shape or not back.is_floating_point():
            raise CheckFailed(f"from_bins returned {type(back).__name__} {on}; return a float tensor of units, one per "
                              "index")
        if not torch.allclose(back.double(), centres, atol=1e-6):
            if torch.allclose(back.double(), centres - 1.0 / bins, atol=1e-6):
                mistake = "it gives each bin's lower edge; the centre lies half a bin's width above it"
            else:
                mistake = "bin k's centre is the middle of its units, half a bin's width above its lower edge"
            raise CheckFailed(f"from_bins is wrong {on}: {mistake}.")
