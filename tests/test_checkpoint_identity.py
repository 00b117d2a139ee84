"""The policy network bit for bit: refactors of labkit.policy must leave weights and outputs unchanged.

Why: every checkpoint (``data/checkpoints/ours.pt``, the notebooks' cached policies) is a
state_dict whose names and shapes are the network's modules; the order in which the network
registers its parameters decides their initial values under a seed and Adam's parameter groups,
so a seeded training run gives the same weights only while that order holds. This test holds
each configuration of :data:`labkit.policy.CONFIGS` to what the code gave when it was recorded
(``tests/policy_identity.json``):

- the shipped checkpoint, loaded and run (forward, ``act`` and ``explain``) on a seeded batch;
- every configuration built under ``torch.manual_seed(0)``: its layout, its state_dict's values
  and a forward pass on a seeded batch.

The layout (state_dict names in order, dtypes and shapes, and the parameters' order) is a sha256
digest, exact on any machine. Values are compared with a tolerance: each state tensor by its sum
and its sum of magnitudes (float64), the outputs element by element. A CPU whose kernels round
differently (AVX2, AMX, Apple's) moves them in the last bits, which the tolerance allows; a
changed initialisation, a reordered parameter or a changed network moves them by orders of
magnitude more. After a deliberate change of the network, write the new values with
``python tests/test_checkpoint_identity.py --write`` and say why in the commit.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from labkit.catalog import NUM_SEMANTIC_IDS
from labkit.checkpoints import load_policy
from labkit.policy import CONFIGS, VIEWS, Policy

CHECKPOINT = Path(__file__).resolve().parents[1] / "data" / "checkpoints" / "ours.pt"
#: Observations per seeded batch.
BATCH = 2
#: Instruction of the seeded ``act`` and ``explain``.
INSTRUCTION = "put the cyan star into the pink pan"
#: Seed of the random observations (uint8 images, ids, instruction vectors).
INPUT_SEED = 1234
#: What the code gave when recorded: per checkpoint or configuration, its layout digest, its
#: state tensors' sums and the outputs on seeded input.
RECORDED_FILE = Path(__file__).with_name("policy_identity.json")
#: Tolerance of a value (a sum, an output) across CPU kernels: ``|a - b| <= ATOL + RTOL * |b|``.
RTOL = 1e-4
ATOL = 1e-5


def _feed(digest, value) -> None:
    array = np.ascontiguousarray(value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else value)
    digest.update(f"{array.dtype.str}{array.shape}".encode())
    digest.update(array.tobytes())


def _digest(named: dict) -> str:
    """sha256 (first 16 hex digits) of named arrays in their order: names, dtypes, shapes and bytes."""
    digest = hashlib.sha256()
    for name, value in named.items():
        digest.update(name.encode())
        _feed(digest, value)
    return digest.hexdigest()[:16]


def _text(lines) -> np.ndarray:
    return np.frombuffer("\n".join(lines).encode(), np.uint8)


def _state_digest(policy: Policy) -> str:
    """The state_dict in order, and the order of the parameters (Adam's groups follow it)."""
    return _digest({"parameters": _text(name for name, _ in policy.named_parameters()), **policy.state_dict()})


def _layout_digest(policy: Policy) -> str:
    """What a checkpoint must match, exact on any CPU: state_dict names in order, dtypes and shapes."""
    return _digest({"layout": _text(f"{k} {v.dtype} {tuple(v.shape)}" for k, v in policy.state_dict().items()),
                    "parameters": _text(name for name, _ in policy.named_parameters())})


def _batch(config, seed: int = INPUT_SEED) -> dict[str, torch.Tensor]:
    """A seeded batch of observations at the config's rendered size, as the dataset gives them."""
    g = torch.Generator().manual_seed(seed)
    size, n = config.observation_size, config.frames
    batch = {f"rgb_{v}": torch.randint(0, 256, (BATCH, n, *size, 3), dtype=torch.uint8, generator=g) for v in VIEWS}
    batch.update({f"seg_{v}": torch.randint(0, NUM_SEMANTIC_IDS, (BATCH, n, *size), dtype=torch.uint8, generator=g)
                  for v in VIEWS})
    batch["ee_state"] = torch.tensor([[1.0, 0.0], [0.0, 1.0]])[:BATCH]
    batch["language"] = torch.randn(BATCH, config.language_dim, generator=g)
    return batch


def _history(config, seed: int = INPUT_SEED) -> list[dict[str, np.ndarray]]:
    """Two seeded observations as the env gives them (one frame each), for ``act`` and ``explain``."""
    batch = _batch(config, seed)
    return [{**{f"{kind}_{v}": batch[f"{kind}_{v}"][t, -1].numpy() for kind in ("rgb", "seg") for v in VIEWS},
             "ee_state": batch["ee_state"][t].numpy()} for t in range(BATCH)]


@pytest.fixture(autouse=True)
def one_thread():
    """One CPU thread: reductions then add in one order whatever the machine's core count."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def language():
    """A frozen encoder of this module's own for every policy built here, loaded before any seeded build.

    The process's shared encoder caches every text it has encoded, perhaps under another thread
    count, whose vectors differ in the last bits; this one encodes the item names afresh.
    """
    from labkit import language as lk_language

    encoder = lk_language.LanguageEncoder()
    shared = lk_language.shared_encoder
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(lk_language, "shared_encoder", lambda model=None: encoder if model is None else shared(model))
        yield encoder


def _state_sums(policy: Policy) -> dict[str, list[float]]:
    """Each state tensor's sum and sum of magnitudes (float64), in the state_dict's order."""
    return {name: [float(value.double().sum()), float(value.double().abs().sum())]
            for name, value in policy.state_dict().items()}


def _values(named: dict) -> dict[str, list]:
    """Named outputs as nested lists of floats."""
    return {name: np.asarray(value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else value,
                             dtype=np.float64).tolist() for name, value in named.items()}


def checkpoint_record() -> dict:
    """The shipped checkpoint: its layout, its loaded weights, forward, act and explain on seeded input."""
    policy = load_policy(CHECKPOINT)
    with torch.no_grad():
        out = policy(_batch(policy.config))
    history = _history(policy.config)
    action = policy.act(history, INSTRUCTION)
    explained = policy.explain(history, INSTRUCTION)
    return {"layout": _layout_digest(policy), "state": _state_sums(policy), "forward": _values(out),
            "act": _values(action),
            "explain": _values({f"{part} {view}": explained[part][view] for part in ("keypoints", "weights")
                                for view in VIEWS})}


def config_record(name: str) -> dict:
    """A fresh policy of ``name`` built under torch.manual_seed(0): layout, state_dict and forward."""
    torch.manual_seed(0)
    policy = Policy(CONFIGS[name]).eval()
    with torch.no_grad():
        out = policy(_batch(policy.config))
    return {"layout": _layout_digest(policy), "state": _state_sums(policy), "forward": _values(out)}


def assert_same(got: dict, recorded: dict) -> None:
    """The layout exactly; every state sum and output within the tolerance, named when it is not."""
    assert got["layout"] == recorded["layout"], "the state_dict's names, dtypes, shapes or order changed"
    assert list(got["state"]) == list(recorded["state"])
    for part in recorded:
        if part == "layout":
            continue
        assert sorted(got[part]) == sorted(recorded[part]), part
        for name, want in recorded[part].items():
            np.testing.assert_allclose(np.asarray(got[part][name], dtype=np.float64), np.asarray(want, dtype=np.float64),
                                       rtol=RTOL, atol=ATOL, err_msg=f"{part}: {name}")


@pytest.fixture(scope="module")
def recorded() -> dict:
    return json.loads(RECORDED_FILE.read_text(encoding="utf-8"))


def test_the_shipped_checkpoint_gives_the_recorded_outputs(language, recorded):
    assert_same(checkpoint_record(), recorded["ours.pt"])


@pytest.mark.parametrize("name", list(CONFIGS))
def test_each_config_builds_and_runs_as_recorded(name, language, recorded):
    assert_same(config_record(name), recorded[name])


def test_the_digest_sees_a_changed_value_and_order():
    """The digest is not blind: one changed bit, or two names swapped, give another digest."""
    a, b = torch.zeros(3), torch.ones(2)
    assert _digest({"a": a, "b": b}) != _digest({"b": b, "a": a})
    changed = a.clone()
    changed[1] = torch.finfo(torch.float32).tiny
    assert _digest({"a": a, "b": b}) != _digest({"a": changed, "b": b})


def test_the_tolerance_sees_a_reinitialised_network(language, recorded):
    """Another seed's initial weights are far outside the tolerance: the comparison is not blind."""
    torch.manual_seed(1)
    policy = Policy(CONFIGS["paper"]).eval()
    with pytest.raises(AssertionError):
        assert_same({"layout": _layout_digest(policy), "state": _state_sums(policy)},
                    {key: recorded["paper"][key] for key in ("layout", "state")})


if __name__ == "__main__":  # python tests/test_checkpoint_identity.py --write: record the current code
    if sys.argv[1:] != ["--write"]:
        sys.exit("usage: python tests/test_checkpoint_identity.py --write")
    torch.set_num_threads(1)
    from labkit.language import shared_encoder

    shared_encoder()
    record = {"ours.pt": checkpoint_record(), **{name: config_record(name) for name in CONFIGS}}
    RECORDED_FILE.write_text(json.dumps(record, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {RECORDED_FILE.name}")
