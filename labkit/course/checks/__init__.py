"""Checks for the notebooks' exercises: ``checks.check_release_rule(my_release_rule)``.

Why this exists: an exercise is only useful if a student learns *what* is wrong with an answer.
Each check runs the student's function on a handful of chosen inputs and compares it with labkit's
reference implementation. When an answer is wrong, :class:`CheckFailed` names the input it got
wrong and says what was expected *in kind* (which rule or which equation the answer broke), and,
where a common mistake explains the result, which one. The expected value itself is never
printed when it would give the answer away. A right answer prints one line saying how many cases
it passed.

An unanswered exercise raises ``NotImplementedError``; a check lets it through, so the notebook's
check cell shows the exercise's hint (the cell is tagged ``raises-exception``, so the notebook runs
on). Every check runs in milliseconds, except :func:`check_algorithm_1`, which rolls out a few
small real episodes (about a second). Whatever else an answer does (loop forever, return the wrong
kind of value, change its inputs, print a flood), the check ends with :class:`CheckFailed`
feedback: the student's function runs under a time limit nothing in it can swallow
(``guard.py``), and what it returns is checked for its kind before its value (``kinds.py``).

After its check, a notebook wraps the answer, ``release_rule = checks.exercise(my_release_rule,
lkenv.release_rule)``: :func:`exercise` uses labkit's version while the exercise is unanswered
(``fallback.py``). So a notebook needs only ``from labkit.course import checks``.

One module per notebook, named after the stage it checks: notebook 01's checks are in
``labkit/course/checks/env.py``, notebook 04's in ``labkit/course/checks/embedding.py``, notebook 08's in ``generalization.py``, notebook 09's in ``dagger.py``; what they share (the
error, tolerances, wording, the time limit) is in ``labkit/course/checks/common.py``. Every check is imported
here, so ``labkit.course.checks.check_...`` is the name a notebook uses.
"""

from labkit.course.checks.common import CheckFailed
from labkit.course.checks.fallback import exercise, whose
from labkit.course.checks.env import check_release_rule, check_to_container_frame, check_rests_inside
from labkit.course.checks.oracle import check_waypoint, check_yaw_quat
from labkit.course.checks.demos import HURRIED_MOVE_STEPS, check_algorithm_1, check_failure_filter
from labkit.course.checks.embedding import check_aligned_input, check_normalize_pos, check_bc_loss
from labkit.course.checks.stacking import check_stack_frames, check_early_fusion
from labkit.course.checks.language import check_cosine_similarity, check_mean_pool
from labkit.course.checks.experiment import check_success_interval, check_average_success
from labkit.course.checks.generalization import check_lookalikes, check_wording_of
from labkit.course.checks.dagger import check_dagger_loop, check_hovering_near

__all__ = [
    "CheckFailed",
    "exercise",  # the notebooks' wrapper of an answer: labkit's version until it is answered
    "whose",  # what a printout calls that answer: "your rule", or labkit's
    "HURRIED_MOVE_STEPS",  # notebook 03 shows the failure filter on an arm this hurried
    "check_release_rule",
    "check_to_container_frame",
    "check_rests_inside",
    "check_waypoint",
    "check_yaw_quat",
    "check_failure_filter",
    "check_algorithm_1",
    "check_aligned_input",
    "check_normalize_pos",
    "check_bc_loss",
    "check_stack_frames",
    "check_early_fusion",
    "check_cosine_similarity",
    "check_mean_pool",
    "check_success_interval",
    "check_average_success",
    "check_lookalikes",
    "check_wording_of",
    "check_hovering_near",
    "check_dagger_loop",
]
