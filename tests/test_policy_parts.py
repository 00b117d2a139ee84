"""Stages 4–6 piece by piece: embeddings, stacking, the frozen language model, the policy and its loss."""

from pathlib import Path

import numpy as np
import pytest
import torch

from labkit import catalog
from labkit.embedding import ObjectEmbedding, aligned_input
from labkit.checkpoints import CheckpointError, load_policy, save_policy
from labkit.policy import CONFIGS, Policy, bc_loss, denormalize_pos, get_config, normalize_pos
from labkit.stacking import early_fusion, frame_indices, stack_frames, stack_observations


# ------------------------------------------------------------------ §3.3.1 embedding

def test_embedding_shapes_and_alignment():
    emb = ObjectEmbedding(catalog.NUM_SEMANTIC_IDS, 8)
    masks = torch.zeros(2, 4, 6, dtype=torch.uint8)
    masks[0, 1, 2] = 20
    out = emb(masks)
    assert out.shape == (2, 8, 4, 6)
    assert torch.equal(out[0, :, 1, 2], emb.table.weight[20])  # the pixel's vector is its id's row
    assert torch.equal(out[1, :, 0, 0], emb.table.weight[0])
    rgb = torch.full((2, 4, 6, 3), 255, dtype=torch.uint8)
    f = aligned_input(rgb, masks, emb)
    assert f.shape == (2, 3 + 8, 4, 6) and torch.all(f[:, :3] == 1.0)
    assert aligned_input(rgb, masks, None).shape == (2, 3, 4, 6)


def test_embedding_vectors_are_its_rows_and_its_gradient_is_the_embeddings():
    """``vectors`` (channels last, what the policy reads) looks up the same rows as nn.Embedding,
    and its gradient is nn.Embedding's, the same from run to run."""
    emb = ObjectEmbedding(catalog.NUM_SEMANTIC_IDS, 8)
    masks = torch.randint(0, catalog.NUM_SEMANTIC_IDS, (3, 5, 7), generator=torch.Generator().manual_seed(1))
    assert torch.equal(emb.vectors(masks), emb.table(masks.long())) and torch.equal(emb(masks), emb.vectors(masks).movedim(-1, -3))
    upstream = torch.randn(3, 5, 7, 8, generator=torch.Generator().manual_seed(2))
    grads = []
    for lookup in (emb.vectors, emb.vectors, lambda m: emb.table(m.long())):
        emb.zero_grad(set_to_none=True)
        (lookup(masks) * upstream).sum().backward()
        grads.append(emb.table.weight.grad.clone())
    assert torch.equal(grads[0], grads[1])
    torch.testing.assert_close(grads[0], grads[2], rtol=1e-6, atol=1e-6)


def test_embedding_bad_ids():
    emb = ObjectEmbedding(10, 4)
    with pytest.raises(ValueError, match="0..9"):
        emb(torch.tensor([[10]]))
    with pytest.raises(TypeError, match="integer ids"):
        emb(torch.zeros(1, 1))
    with pytest.raises(ValueError, match="positive"):
        ObjectEmbedding(0, 4)


# ------------------------------------------------------------------ §3.3.2 stacking

def test_stack_frames_repeats_the_first():
    assert stack_frames(["a"], 4) == ["a", "a", "a", "a"]
    assert stack_frames(["a", "b", "c"], 4) == ["a", "a", "b", "c"]
    assert stack_frames(list("abcdef"), 4) == list("cdef")
    assert stack_frames(list("abc"), 1) == ["c"]
    assert frame_indices(0, 3) == [0, 0, 0] and frame_indices(5, 2) == [4, 5]


def test_stacking_bad_input():
    with pytest.raises(ValueError, match="empty"):
        stack_frames([], 4)
    with pytest.raises(ValueError, match="at least 1"):
        frame_indices(2, 0)
    with pytest.raises(ValueError, match="batch, frames"):
        early_fusion(torch.zeros(2, 3, 4, 5))


def test_stack_observations_and_early_fusion():
    history = [{"rgb_top": np.full((2, 3, 3), t, np.uint8)} for t in range(3)]
    stacked = stack_observations(history, 4)
    assert stacked["rgb_top"].shape == (4, 2, 3, 3)
    assert stacked["rgb_top"][:, 0, 0, 0].tolist() == [0, 0, 1, 2]
    x = torch.arange(2 * 3 * 2 * 1 * 1).reshape(2, 3, 2, 1, 1)
    assert early_fusion(x).shape == (2, 6, 1, 1)
    assert early_fusion(x)[1, :, 0, 0].tolist() == x[1].reshape(-1).tolist()


# ------------------------------------------------------------------ §3.3.3 language

@pytest.fixture(scope="module")
def encoder():
    from labkit.language import LanguageEncoder

    return LanguageEncoder()


def test_language_vectors_are_frozen_cached_and_distinct(encoder):
    assert encoder.dim == 384
    assert all(not p.requires_grad for p in encoder.model.parameters())
    before = [p.clone() for p in encoder.model.parameters()]
    a = encoder.encode(["put the cyan star into the pink pan", "put the red block into the green bowl"])
    again = encoder.encode("put the cyan star into the pink pan")
    assert a.shape == (2, 384) and a.dtype == torch.float32 and not a.requires_grad
    assert torch.equal(a[0], again[0]) and encoder.cache_size == 2
    assert torch.cosine_similarity(a[0], a[1], dim=0) < 0.99
    assert all(torch.equal(p, q) for p, q in zip(before, encoder.model.parameters()))


def test_language_model_errors(tmp_path):
    from labkit.language import LanguageEncoder

    with pytest.raises(FileNotFoundError, match="does not exist"):
        LanguageEncoder(str(tmp_path / "no" / "such-model"))
    with pytest.raises(OSError, match="offline"):
        LanguageEncoder(str(tmp_path))  # a folder that holds no model
    with pytest.raises(OSError, match="offline"):
        LanguageEncoder("distilbert-base-uncased-not-in-cache")


def test_mean_pool_is_the_encoders_pooling() -> None:
    """The encoder's vector of a text is mean_pool of its token vectors, whatever the batch's padding."""
    from labkit import language

    encoder = language.shared_encoder()
    texts = ["put the cyan star into the pink pan", "put the red L-shaped block into the green bowl"]
    vectors, mask = encoder.token_vectors(texts)
    assert mask[0].sum() < mask[1].sum()  # the first text is padded
    assert torch.equal(language.mean_pool(*encoder.token_vectors(texts[:1]))[0], encoder.encode(texts[0])[0])
    assert torch.allclose(language.mean_pool(vectors, mask), encoder.encode(texts), atol=1e-5)
    assert not torch.allclose(vectors.mean(dim=1)[0], encoder.encode(texts[0])[0], atol=1e-3)
    assert encoder.tokens(texts[0])[0] == "[CLS]" and encoder.tokens(texts[0])[-1] == "[SEP]"


# ------------------------------------------------------------------ the policy

def _batch(config, b=2, size=(32, 64)):
    g = torch.Generator().manual_seed(0)
    n = config.frames
    batch = {f"rgb_{v}": torch.randint(0, 256, (b, n, *size, 3), dtype=torch.uint8, generator=g) for v in ("top", "front")}
    batch.update({f"seg_{v}": torch.randint(0, 52, (b, n, *size), dtype=torch.uint8, generator=g) for v in ("top", "front")})
    batch["ee_state"] = torch.tensor([[1.0, 0.0]] * b)
    batch["language"] = torch.randn(b, config.language_dim, generator=g)
    return batch


@pytest.mark.parametrize("name", list(CONFIGS))
def test_policy_shapes_per_config(name):
    policy = Policy.from_config(name, image_size=(16, 32))
    assert policy.trunk.conv1.in_channels == policy.config.in_channels
    assert (policy.embedding is None) == (name == "no_embedding")
    out = policy(_batch(policy.config))
    assert out["pos"].shape == (2, 3) and out["rot"].shape == (2, 4) and out["release"].shape == (2,)


def test_ours_has_embedding_and_four_frames():
    ours = get_config("ours")
    assert ours.embedding_dim > 0 and ours.frames == 4 and ours.in_channels == 4 * (3 + ours.embedding_dim)
    assert get_config("no_stacking").frames == 1 and get_config("no_embedding").embedding_dim == 0


def test_bad_config_names():
    with pytest.raises(ValueError, match="valid: ours, no_embedding, no_stacking"):
        get_config("mine")
    with pytest.raises(ValueError, match="unknown config field"):
        get_config("ours", layers=50)


def test_loss_matches_a_hand_computation():
    pred = {"pos": torch.tensor([[0.0, 0.0, 0.0]]), "rot": torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
            "release": torch.tensor([0.2])}
    target = {"pos": torch.tensor([[0.3, 0.0, -0.3]]), "rot": torch.tensor([[0.0, 1.0, 0.0, 0.0]]),
              "release": torch.tensor([1.0])}
    total, terms = bc_loss(pred, target, weights=(2.0, 1.0, 0.5))
    assert terms["pos"].item() == pytest.approx((0.09 + 0.09) / 3)   # eq. (1): mean over x, y, z
    assert terms["rot"].item() == pytest.approx((1 + 1) / 4)          # eq. (2): mean over a, b, c, d
    assert terms["release"].item() == pytest.approx(0.64)             # eq. (3)
    assert total.item() == pytest.approx(2 * 0.06 + 0.5 + 0.5 * 0.64)


def test_pos_normalization_round_trips():
    from labkit.env import WORKSPACE_M

    corners = torch.tensor(WORKSPACE_M.T, dtype=torch.float32)
    assert torch.allclose(normalize_pos(corners), torch.tensor([[-1.0] * 3, [1.0] * 3]))
    x = torch.tensor([[0.5, 0.1, 0.2]])
    assert torch.allclose(denormalize_pos(normalize_pos(x)), x)


def test_checkpoint_round_trip_and_mismatch(tmp_path):
    policy = Policy.from_config("no_stacking", image_size=(16, 32))
    batch = _batch(policy.config)
    policy.eval()
    path = save_policy(policy, tmp_path / "p.pt")
    loaded = load_policy(path)
    assert loaded.config == policy.config
    with torch.no_grad():
        assert torch.equal(loaded(batch)["pos"], policy(batch)["pos"])
    half = load_policy(save_policy(policy, tmp_path / "half.pt", half=True))
    with torch.no_grad():
        assert torch.allclose(half(batch)["pos"], policy(batch)["pos"], atol=5e-2)
    assert load_policy(path, config="no_stacking").config.name == "no_stacking"
    with pytest.raises(CheckpointError, match="not the requested"):
        load_policy(path, config="ours")
    with pytest.raises(FileNotFoundError):
        load_policy(tmp_path / "missing.pt")
    broken = tmp_path / "broken.pt"
    broken.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="not a readable labkit checkpoint"):
        load_policy(broken)
    assert not list(tmp_path.glob(".*")), "atomic save leaves no temp file"


def test_a_homework_saves_its_policy_and_loads_it_back_through_labkits_top_level_names(tmp_path):
    """The promise to homework: ``labkit.Policy.from_config(name)``, ``policy.save(path)``, ``labkit.load_policy(path)``."""
    import labkit

    policy = labkit.Policy.from_config("ours", image_size=(16, 32)).eval()
    batch = _batch(policy.config)
    path = policy.save(tmp_path / "mine" / "policy.pt", extra={"student": "me"})
    assert path == tmp_path / "mine" / "policy.pt" and save_policy(policy, tmp_path / "same.pt", extra={"student": "me"}).read_bytes() == path.read_bytes()
    loaded = labkit.load_policy(path)
    assert loaded.config == policy.config
    with torch.no_grad():
        assert torch.equal(loaded(batch)["pos"], policy(batch)["pos"])
    assert torch.load(path, weights_only=True)["extra"] == {"student": "me"}
    assert policy.save(tmp_path / "half.pt", half=True).stat().st_size < 0.6 * path.stat().st_size


def test_policy_acts_in_the_env(encoder):
    from labkit.env import PutInEnv

    env = PutInEnv(image_size=(32, 64))
    obs, info = env.reset(seed=0)
    policy = Policy.from_config("ours", image_size=(32, 64))
    policy._language = encoder
    action = policy.act([obs], info["instruction"])
    assert env.action_space.contains({**action, "release": np.int64(action["release"])})
    env.step(action)
    env.close()


# ---------------------------------------------------------------- language keypoints (labkit's addition)

def test_item_centroids_by_hand():
    from labkit.keypoints import item_centroids

    masks = torch.zeros(1, 2, 3, 5, dtype=torch.uint8)  # 2 frames of 3x5; u spans -1..1 over 5 columns
    masks[0, 0, 0, 0] = 7  # top-left corner in frame 0
    masks[0, 1, 2, 4] = 7  # bottom-right corner in frame 1: pooled over frames, the centre
    masks[0, 1, 1, 1] = 9
    centroids, counts = item_centroids(masks, 10)
    assert counts[0, 7] == 2 and counts[0, 9] == 1 and counts[0, 3] == 0
    assert torch.allclose(centroids[0, 7], torch.tensor([0.0, 0.0]))
    assert torch.allclose(centroids[0, 9], torch.tensor([-0.5, 0.0]))
    assert torch.equal(centroids[0, 3], torch.zeros(2))  # absent: (0, 0)


def test_language_keypoints_follow_the_scored_item():
    from labkit.keypoints import LanguageKeypoints, LinearItemScores

    kp = LanguageKeypoints(LinearItemScores(language_dim=4, num_ids=10, queries=1))
    with torch.no_grad():
        kp.scores.query.weight.zero_()
        kp.scores.query.bias.zero_()
        kp.scores.query.weight[5, 0] = 50.0  # language feature 0 votes for id 5
        kp.scores.query.weight[0, 0] = 500.0  # ...and, louder, for the background, which must never be chosen
    masks = torch.zeros(1, 1, 3, 5, dtype=torch.uint8)
    masks[0, 0, 2, 4] = 5
    masks[0, 0, 0, 0] = 6
    point = kp(masks, torch.tensor([[1.0, 0.0, 0.0, 0.0]]))
    assert point.shape == (1, 2)
    assert torch.allclose(point, torch.tensor([[1.0, 1.0]]), atol=1e-4)  # id 5's corner
    absent = kp(torch.zeros(1, 1, 3, 5, dtype=torch.uint8), torch.tensor([[1.0, 0.0, 0.0, 0.0]]))
    assert torch.all(torch.isfinite(absent))  # nothing present: a finite (0, 0)-ish point, not NaN


def test_name_scores_pick_the_named_items_before_any_training(encoder):
    """Untrained, the name scorer already ranks the instruction's object and container first."""
    from labkit.catalog import ITEMS, format_instruction, is_container, semantic_id
    from labkit.keypoints import NameItemScores, item_names

    scores = NameItemScores(encoder.encode(item_names()), queries=1)
    objects = [i for i in ITEMS if not is_container(i)]
    containers = [i for i in ITEMS if is_container(i)]
    pairs = [(objects[k], containers[(3 * k) % len(containers)]) for k in range(len(objects))]
    with torch.no_grad():
        s = scores(encoder.encode([format_instruction(o, c) for o, c in pairs]))[:, 0]  # (B, ids)
    object_ids = torch.tensor([semantic_id(i) for i in objects])
    container_ids = torch.tensor([semantic_id(i) for i in containers])
    for row, (o, c) in zip(s, pairs):
        assert object_ids[row[object_ids].argmax()] == semantic_id(o)
        assert container_ids[row[container_ids].argmax()] == semantic_id(c)


def test_unknown_keypoint_scoring():
    with pytest.raises(ValueError, match="valid: names, linear"):
        Policy.from_config("ours", keypoint_scoring="words")


def test_a_labkit_0_3_checkpoint_still_loads(tmp_path):
    """Checkpoints written before the scorers became modules (keypoints.query.*) still load."""
    old = Policy.from_config("ours", keypoint_scoring="linear", image_size=(16, 32), observation_size=(16, 32))
    path = save_policy(old, tmp_path / "old.pt")
    payload = torch.load(path, weights_only=True)
    payload["state_dict"] = {k.replace("keypoint_head.keypoints.scores.query", "keypoints.query")
                             .replace("keypoint_head.pos.", "keypoint_pos."): v  # labkit 0.3.0's names
                             for k, v in payload["state_dict"].items()}
    torch.save(payload, path)
    loaded = load_policy(path)
    assert torch.equal(loaded.keypoints.scores.query.weight, old.keypoints.scores.query.weight)


def test_the_shipped_checkpoint_loads_bit_for_bit(tmp_path):
    """data/checkpoints/ours.pt loads with every tensor unchanged, and so does the same checkpoint written
    with labkit 0.4's names, from before KeypointHead (keypoints.*, keypoint_pos.*)."""
    from labkit.checkpoints import current_name

    path = Path(__file__).resolve().parents[1] / "data" / "checkpoints" / "ours.pt"
    payload = torch.load(path, map_location="cpu", weights_only=True)
    stored = payload["state_dict"]
    state = load_policy(path).state_dict()
    assert sorted(current_name(k) for k in stored) == sorted(state)
    for key, value in stored.items():
        assert torch.equal(state[current_name(key)], value.float() if value.is_floating_point() else value), key
    old_names = {k.replace("keypoint_head.keypoints.", "keypoints.").replace("keypoint_head.pos.", "keypoint_pos."): v
                 for k, v in stored.items()}
    assert any(k.startswith("keypoint_pos.") for k in old_names) and any(k.startswith("keypoints.scores.") for k in old_names)
    torch.save({**payload, "state_dict": old_names}, tmp_path / "labkit_0_4.pt")
    old_state = load_policy(tmp_path / "labkit_0_4.pt").state_dict()
    assert sorted(old_state) == sorted(state) and all(torch.equal(old_state[k], state[k]) for k in state)


@pytest.mark.parametrize("size", [(1, 2), (2, 4), (1, 1), (5, 3), (1, 5)])
@pytest.mark.parametrize("layout", [torch.channels_last, torch.contiguous_format])
@pytest.mark.parametrize("stride", [1, 2])
def test_a_trimmed_convolution_is_the_convolution(size, layout, stride):
    """TrimmedConv2d gives Conv2d's outputs and gradients where its kernel meets padding only, the
    skipped taps' gradient exactly zero and laid out as the weight is."""
    from labkit.policy import TrimmedConv2d

    torch.manual_seed(0)
    plain = torch.nn.Conv2d(16, 8, 3, stride=stride, padding=1, bias=stride == 2).to(memory_format=layout)
    trimmed = torch.nn.Conv2d(16, 8, 3, stride=stride, padding=1, bias=stride == 2).to(memory_format=layout)
    trimmed.load_state_dict(plain.state_dict())
    trimmed.__class__ = TrimmedConv2d
    x = torch.randn(4, 16, *size).to(memory_format=layout)
    a, b = x.clone().requires_grad_(), x.clone().requires_grad_()
    out_plain, out_trimmed = plain(a), trimmed(b)
    torch.testing.assert_close(out_trimmed, out_plain, rtol=1e-5, atol=1e-5)
    upstream = torch.randn_like(out_plain)
    (out_plain * upstream).sum().backward()
    (out_trimmed * upstream).sum().backward()
    torch.testing.assert_close(b.grad, a.grad, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(trimmed.weight.grad, plain.weight.grad, rtol=1e-5, atol=1e-5)
    assert trimmed.weight.grad.stride() == trimmed.weight.stride()
    if stride == 2:
        torch.testing.assert_close(trimmed.bias.grad, plain.bias.grad, rtol=1e-5, atol=1e-5)
    if size[0] == 1:  # a one-row map: the kernel's first and last rows meet only the padding
        assert not trimmed.weight.grad[:, :, [0, 2]].any()


def test_keypoint_head_sizes():
    """The MLP's input and the keypoints' linear map, from the named sizes (2 views, K keypoints)."""
    from labkit.keypoints import KeypointHead
    from labkit.policy import EE_STATE_SIZE, RESNET18_FEATURES, VIEWS

    policy = Policy.from_config("ours", image_size=(16, 32), observation_size=(16, 32))
    head = policy.keypoint_head
    assert isinstance(head, KeypointHead) and policy.keypoints is head.keypoints and policy.keypoint_pos is head.pos
    k = policy.config.keypoints
    assert head.out_features == 2 * k * len(VIEWS)
    assert head.pos.in_features == 2 * 2 * 2 * len(VIEWS) * k + 2  # keypoint_xy: the cup state's offsets too
    assert policy.head[0].in_features == (RESNET18_FEATURES * len(VIEWS) + policy.config.language_dim
                                          + EE_STATE_SIZE + head.out_features)
    paper = Policy.from_config("paper", image_size=(16, 32), observation_size=(16, 32))
    assert paper.keypoint_head is None and paper.keypoints is None and paper.keypoint_pos is None
    assert paper.head[0].in_features == RESNET18_FEATURES * len(VIEWS) + paper.config.language_dim + EE_STATE_SIZE


def test_keypoints_need_the_embedding():
    with pytest.raises(ValueError, match="embedding_dim"):
        Policy.from_config("no_embedding", keypoints=2)


def test_keypoint_terms_pick_by_cup_state():
    from labkit.keypoints import keypoint_terms

    points = torch.tensor([[0.5, -0.5]])
    empty = keypoint_terms(points, torch.tensor([[1.0, 0.0]]))
    holding = keypoint_terms(points, torch.tensor([[0.0, 1.0]]))
    assert empty.shape == holding.shape == (1, 8)
    assert torch.equal(empty[0, 4:], torch.zeros(4)) and torch.equal(holding[0, :4], torch.zeros(4))
    assert torch.allclose(empty[0, :4], torch.tensor([0.5, -0.5, 0.25, 0.25]))


def test_keypoint_xy_reads_the_plane_from_the_keypoints_alone():
    """With keypoint_xy, x and y are the keypoint path's; the MLP head adds to z only."""
    config = get_config("ours", image_size=(32, 64), observation_size=(32, 64))
    assert config.keypoint_xy
    policy = Policy(config).eval()
    batch = _batch(config)
    with torch.no_grad():
        before = policy(batch)["pos"]
        policy.head[-1].bias[:3] += torch.tensor([0.3, -0.2, 0.1])  # shift what the head says about pos
        after = policy(batch)["pos"]
    assert torch.allclose(after[:, :2], before[:, :2])
    assert torch.allclose(after[:, 2], before[:, 2] + 0.1, atol=1e-5)


def test_keypoint_xy_needs_keypoints():
    with pytest.raises(ValueError, match="keypoints > 0"):
        Policy.from_config("no_embedding", keypoint_xy=True)
