"""DAgger loops a student might write (notebook 09's exercise), shared by the tests of the check
(tests/test_checks.py, tests/test_attacks_checks.py) and of the comparison that refuses them
(tests/test_dagger.py). Each has the signature of :func:`labkit.dagger.dagger_loop`. Also
:func:`without_times`: a comparison's results without what varies run to run (tests/test_dagger.py,
tests/test_folder_locks.py)."""

from labkit import dagger

#: The keys of a comparison's results that hold times or the device: everything else is the same run to run.
TIMES = {"train_s", "eval_s", "rollout_s", "seconds", "wall_s", "demos_s", "device"}


def without_times(value):
    """``value`` (results, nested dicts and lists) without the keys of :data:`TIMES`."""
    if isinstance(value, dict):
        return {k: without_times(v) for k, v in value.items() if k not in TIMES}
    if isinstance(value, list):
        return [without_times(v) for v in value]
    return value


def policy_zero_every_round(policy, rounds, roll_out, retrain):
    """Rolls out the starting policy every round, not the latest."""
    policies, aggregate = [policy], []
    for r in range(1, rounds + 1):
        aggregate = aggregate + roll_out(policy, r)
        policies.append(retrain(aggregate, r))
    return policies


def latest_round_only(policy, rounds, roll_out, retrain):
    """Retrains on the newest round's episodes alone: no aggregation."""
    policies = [policy]
    for r in range(1, rounds + 1):
        policies.append(retrain(roll_out(policies[-1], r), r))
    return policies


def rounds_from_zero(policy, rounds, roll_out, retrain):
    """Numbers its rounds 0 to rounds - 1."""
    policies, aggregate = [policy], []
    for r in range(rounds):
        aggregate = aggregate + roll_out(policies[-1], r)
        policies.append(retrain(aggregate, r))
    return policies


def retrain_first(policy, rounds, roll_out, retrain):
    """Retrains before it rolls out."""
    policies, aggregate = [policy], []
    for r in range(1, rounds + 1):
        policies.append(retrain(aggregate, r))
        aggregate = aggregate + roll_out(policies[-1], r)
    return policies


def one_round_too_many(policy, rounds, roll_out, retrain):
    """Runs a round more than asked."""
    return dagger.dagger_loop(policy, rounds + 1, roll_out, retrain)[:rounds + 1]


def no_round_zero(policy, rounds, roll_out, retrain):
    """Leaves the starting policy out of what it returns."""
    return dagger.dagger_loop(policy, rounds, roll_out, retrain)[1:]


def extends_one_list(policy, rounds, roll_out, retrain):
    """Right: it grows one list in place, and retrain sees the list as it is when called."""
    policies, aggregate = [policy], []
    for r in range(1, rounds + 1):
        aggregate.extend(roll_out(policies[-1], r))
        policies.append(retrain(aggregate, r))
    return policies
