"""One batch path: DemoDataset.batch is what training consumes, ds[i] one row of it; shrinking once
gives exactly what the policy makes of the full-size images."""

import numpy as np
import pytest
import torch

from labkit.dataset import DemoDataset, collect_demos
from labkit.policy import Policy, get_config, shrink


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    path = tmp_path_factory.mktemp("batches")
    collect_demos(path, 2, seed=0, workers=1, image_size=(32, 64))
    return path


def test_an_item_is_one_row_of_a_batch(folder):
    ds = DemoDataset(folder, frames=4)
    batch = ds.batch(np.arange(len(ds)))
    assert batch["rgb_top"].shape == (len(ds), 4, 32, 64, 3) and batch["release"].shape == (len(ds),)
    for i in (0, 3, 5):
        item = ds[i]
        for key, value in batch.items():
            assert torch.equal(value[i], item[key].reshape(value[i].shape)), key
    assert batch["episode"].tolist() == [0, 0, 0, 0, 1, 1, 1, 1]


def test_shrunk_images_are_what_the_policy_sees(folder):
    """Pre-shrunk batches give the network bit-identical inputs to shrinking at every step."""
    ds = DemoDataset(folder, frames=4)
    policy = Policy(get_config("ours", image_size=(16, 32), observation_size=(32, 64))).eval()
    index = np.array([1, 6])
    full, small = ds.batch(index), ds.batch(index, image_size=(16, 32))
    assert small["rgb_top"].dtype == torch.float32 and small["rgb_top"].shape[2:4] == (16, 32)
    for view in ("top", "front"):
        a = policy.view_input(full[f"rgb_{view}"], full[f"seg_{view}"])
        b = policy.view_input(small[f"rgb_{view}"], small[f"seg_{view}"])
        assert torch.equal(a, b), view
    assert ds.shrunk((16, 32)) is ds.shrunk((16, 32))  # computed once
    assert ds.shrunk((32, 64)) is ds.obs  # the data's own size: nothing to shrink


@pytest.mark.parametrize("config", ["ours", "no_embedding", "no_stacking"])
@pytest.mark.parametrize("shrunk", [False, True])
def test_the_policy_sees_the_textbook_input(folder, config, shrunk):
    """Policy.view_input, built channels-last for the convolutions, is F = [I; M'] of each frame
    (aligned_input) with the frames fused (early_fusion), bit for bit."""
    from labkit.embedding import aligned_input
    from labkit.stacking import early_fusion

    policy = Policy(get_config(config, image_size=(16, 32), observation_size=(32, 64))).eval()
    n = policy.config.frames
    batch = DemoDataset(folder, frames=n).batch(np.array([0, 5]), image_size=(16, 32) if shrunk else None)
    for view in ("top", "front"):
        rgb, seg = batch[f"rgb_{view}"], batch[f"seg_{view}"]
        b, _, h, w = rgb.shape[:4]
        pixels = shrink(rgb.reshape(b * n, h, w, 3).movedim(-1, 1).float(), (16, 32), masks=False).movedim(1, -1)
        masks = shrink(seg.reshape(b * n, 1, h, w), (16, 32), masks=True)[:, 0] if policy.embedding is not None else None
        want = early_fusion(aligned_input(pixels, masks, policy.embedding).reshape(b, n, -1, 16, 32))
        with torch.no_grad():
            got = policy.view_input(rgb, seg)
        assert got.shape == want.shape and torch.equal(got, want), view
        assert got.is_contiguous(memory_format=torch.channels_last)


def test_with_frames_shares_the_arrays(folder):
    one = DemoDataset(folder)
    four = one.with_frames(4)
    assert four.obs is one.obs and four.frames == 4 and one.frames == 1
    assert torch.equal(four[1]["rgb_top"][-1], one[1]["rgb_top"][0])  # the newest frame is the item's own
    with pytest.raises(ValueError, match="positive integer"):
        one.with_frames(0)


def test_shrink_refuses_uneven_sizes():
    with pytest.raises(ValueError, match="cannot be shrunk evenly"):
        shrink(torch.zeros(1, 3, 32, 64), (12, 32), masks=False)
