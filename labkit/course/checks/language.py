"""Checks of notebook 06, ``06_language_conditioning.ipynb``: a frozen language model (§3.3.3), stage module :mod:`labkit.language`.

The reference functions a student replaces, each with its check:

- :func:`labkit.language.mean_pool` (the sentence vector): :func:`check_mean_pool`
- :func:`labkit.language.cosine_similarity` (how close two instruction vectors are): :func:`check_cosine_similarity`
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from labkit.course.checks.common import CheckFailed, TENSOR_ATOL, answer_values, call_answer, passed, time_limit
from labkit.course.checks.kinds import WrongKind, numbers

__all__ = ["check_cosine_similarity", "check_mean_pool"]


def _as_tensor(name: str, got: Any, what: str, holds: str) -> Any:
    """A student's answer (a tensor, or a numpy array) as float32 CPU values; feedback for anything else."""
    import torch  # torch when a check runs: the checks of notebooks 01-03 import without it

    if isinstance(got, np.ndarray):
        try:
            got = torch.from_numpy(numbers(got))
        except WrongKind as wrong:
            raise CheckFailed(f"{name} returned {wrong} for {what}; return a tensor") from None
    if not isinstance(got, torch.Tensor):
        raise CheckFailed(f"{name} returned {type(got).__name__} for {what}; return a tensor")
    return answer_values(name, got, f"for {what}", holds)


@time_limit()
def check_cosine_similarity(fn: Callable[[Any, Any], Any]) -> None:
    """Check ``fn(a, b) -> (n, m)`` cosines between the rows of ``a`` (n, d) and of ``b`` (m, d).

    The reference is :func:`labkit.language.cosine_similarity`.
    """
    # torch when a check runs: the checks of notebooks 01-03 import without it
    import torch

    from labkit.language import cosine_similarity

    generator = torch.Generator().manual_seed(6)

    def rows(n: int, d: int, scale: float) -> torch.Tensor:
        return torch.randn(n, d, generator=generator) * scale

    a1 = rows(1, 5, 3.0)
    # (the input in words, a, b); the square b comes first, so a missing transpose shows as such
    cases = [
        ("a of shape (2, 3) and b of shape (3, 3)", rows(2, 3, 2.0), rows(3, 3, 0.5)),
        ("a of shape (3, 4) and b of shape (2, 4)", rows(3, 4, 4.0), rows(2, 4, 1.5)),
        ("a of shape (1, 5) and b of shape (3, 5) whose row 1 is 10·a and row 2 is -a",
         a1, torch.cat([rows(1, 5, 1.0), 10.0 * a1, -a1])),
    ]
    for what, a, b in cases:
        got_raw = call_answer("cosine_similarity", fn, a.clone(), b.clone(), on=f"for {what}")
        want = cosine_similarity(a, b)
        got = _as_tensor("cosine_similarity", got_raw, what, "the (n, m) cosines, each in [-1, 1]")
        if tuple(got.shape) != tuple(want.shape):
            if tuple(got.shape) == tuple(want.T.shape):
                mistake = "rows and columns are swapped: entry (i, j) is row i of a against row j of b"
            else:
                mistake = "the result has one row per row of a and one column per row of b, (n, m)"
            raise CheckFailed(f"cosine_similarity returned shape {tuple(got.shape)} for {what}: {mistake}.")
        if torch.allclose(got, want, atol=TENSOR_ATOL):
            continue

        def unit(x: torch.Tensor, dim: int) -> torch.Tensor:
            return x / x.norm(dim=dim, keepdim=True)

        if torch.allclose(got, a @ b.T, atol=1e-4):
            mistake = (f"these are plain dot products u·v (yours reach {float(got.abs().max()):.2f}): divide each "
                       "vector by its length, ‖u‖ ‖v‖, so that a cosine lies in [-1, 1]")
        elif torch.allclose(got, unit(a, 0) @ unit(b, 0).T, atol=1e-4):
            mistake = ("it divides each column by its norm (dim=0); a vector is a row here, so take each row's "
                       "norm, over the last axis (dim=-1)")
        elif b.shape[0] == b.shape[1] and torch.allclose(got, unit(a, -1) @ unit(b, -1), atol=1e-4):
            mistake = ("it multiplies by b, not by its transpose: entry (i, j) is the dot product of row i of a "
                       "and row j of b, so a @ b.T")
        elif torch.allclose(got, unit(a, -1) @ b.T, atol=1e-4) or torch.allclose(got, a @ unit(b, -1).T, atol=1e-4):
            mistake = "only one of a and b is normalised; the cosine divides by both lengths"
        else:
            mistake = "it is not u·v / (‖u‖ ‖v‖) for each row u of a and row v of b"
        raise CheckFailed(f"cosine_similarity is wrong for {what}: {mistake}.")
    return passed("cosine_similarity", len(cases))


@time_limit()
def check_mean_pool(fn: Callable[[Any, Any], Any]) -> None:
    """Check ``fn(token_vectors, attention_mask) -> (B, d)``: each text's mean over its real tokens.

    ``token_vectors`` is (B, T, d) float, ``attention_mask`` (B, T) integers, 1 for a real token and 0
    for padding, as the tokenizer gives them. The reference is :func:`labkit.language.mean_pool`.
    """
    # torch when a check runs: the checks of notebooks 01-03 import without it
    import torch

    from labkit.language import mean_pool

    generator = torch.Generator().manual_seed(66)
    # (the input in words, token lengths, d)
    cases = [
        ("one text of 3 tokens, no padding (B, T, d) = (1, 3, 4)", (3,), 4),
        ("two texts of 5 and 3 tokens, the second padded to T = 5, d = 6", (5, 3), 6),
        ("three texts of 2, 4 and 3 tokens, padded to T = 4, d = 4", (2, 4, 3), 4),
    ]
    for what, lengths, d in cases:
        vectors, mask = _padded_batch(generator, lengths, d)
        got_raw = _call_mean_pool(fn, vectors, mask, what)
        want = mean_pool(vectors, mask)
        got = _as_tensor("mean_pool", got_raw, what, "one d-dimensional vector per text, (B, d)")
        if tuple(got.shape) != tuple(want.shape):
            raise CheckFailed(f"mean_pool returned shape {tuple(got.shape)} for {what}: "
                              f"{_mean_pool_shape_mistake(got, mask)}.")
        if torch.allclose(got, want, atol=TENSOR_ATOL):
            continue
        raise CheckFailed(f"mean_pool is wrong for {what}: {_mean_pool_mistake(got, vectors, mask)}.")
    return passed("mean_pool", len(cases))


def _padded_batch(generator: Any, lengths: Sequence[int], d: int) -> tuple[Any, Any]:
    """(B, T, d) random token vectors and their (B, T) mask for texts of ``lengths`` tokens, padded to the longest."""
    import torch  # torch when a check runs: the checks of notebooks 01-03 import without it

    t = max(lengths)
    vectors = torch.randn(len(lengths), t, d, generator=generator)
    mask = torch.tensor([[1] * n + [0] * (t - n) for n in lengths], dtype=torch.int64)
    vectors = vectors + 5.0 * (1 - mask).unsqueeze(-1)  # padding vectors are not zero in a transformer either
    return vectors, mask


def _call_mean_pool(fn: Callable[[Any, Any], Any], vectors: Any, mask: Any, what: str) -> Any:
    """The answer on copies of the inputs; a size mismatch gets the keepdim hint."""
    try:
        return call_answer("mean_pool", fn, vectors.clone(), mask.clone(), on=f"for {what}")
    except CheckFailed as failed:
        if "must match the size" not in str(failed):
            raise
        raise CheckFailed(f"{failed}; the number of real tokens per text, (B,), divides (B, d) vectors only "
                          "with its axis kept: sum(dim=1, keepdim=True)") from failed.__cause__


def _mean_pool_shape_mistake(got: Any, mask: Any) -> str:
    """Why an answer of the wrong shape has it."""
    if tuple(got.shape) == tuple(mask.shape):
        return ("it averages over the vector axis (d); average over the token axis (dim 1), so each "
                "text keeps a d-dimensional vector")
    return "the result is one d-dimensional vector per text, (B, d): average over the token axis (dim 1)"


def _mean_pool_mistake(got: Any, vectors: Any, mask: Any) -> str:
    """Which common mistake gives ``got``, of the right shape but the wrong values."""
    import torch  # torch when a check runs: the checks of notebooks 01-03 import without it

    m = mask.unsqueeze(-1).float()
    if torch.allclose(got, vectors.mean(dim=1), atol=1e-4):
        return ("the padding tokens are included: their vectors are not zero, so multiply by the mask "
                "before summing, m_t·h_t")
    if torch.allclose(got, (vectors * m).sum(dim=1) / vectors.shape[1], atol=1e-4):
        return ("it divides by T, the padded length, so a text in a batch with longer ones shrinks; divide "
                "by its number of real tokens, Σ_t m_t")
    if torch.allclose(got, (vectors * m).sum(dim=1), atol=1e-4):
        return "it is the sum over the real tokens; divide by their number, Σ_t m_t"
    if got.shape[1] == vectors.shape[1] and torch.allclose(got, (vectors * m).sum(dim=2) / m.sum(dim=1), atol=1e-4):
        return "it sums over the vector axis (d); the mean runs over the token axis (dim 1)"
    return "it is not Σ_t m_t h_t / Σ_t m_t, the mean of each text's real token vectors"
