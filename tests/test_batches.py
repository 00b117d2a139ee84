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
