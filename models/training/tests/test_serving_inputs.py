"""The server computes the networks' input features itself (src/geometry/patch_features.rs, checked there against
tests/data/patch-features.f32); that fixture is `serving_net.serving_inputs` of a real patch, kept current here.

    python3 models/training/tests/test_serving_inputs.py --write    # regenerate the fixture
"""
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
from export import neighbours_of  # noqa: E402
from nets import WIDE_K  # noqa: E402
from serving_net import serving_inputs  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.dirname(HERE)))
FIXTURE = os.path.join(REPO, "tests", "data", "patch-features.f32")
POINTS = 256
COLUMNS = 3 + 43 + 6  # raw xyz, features (the multi-scale ones and the centroid offsets), pca_normals (n16, n64)


def fixture_rows():
    """[POINTS, COLUMNS] float32: a patch of a real validation part in millimetre-like coordinates, then what
    serving_inputs makes of it."""
    import data
    c = data.load_cloud(data.VAL_IDS[1])
    x = data.PatchSampler([c], P=POINTS, seed=1).sample(1)[0] * 50.0 + 100.0
    x = x.astype(np.float32)
    with torch.no_grad():
        feat, normals = serving_inputs(torch.from_numpy(x), torch.from_numpy(neighbours_of(x, WIDE_K)), True, True)
    return np.concatenate([x[0], feat[0].numpy(), normals[0].numpy()], axis=-1).astype("<f4")


def test_the_servers_feature_fixture_is_what_serving_inputs_computes():
    got = np.fromfile(FIXTURE, dtype="<f4").reshape(POINTS, COLUMNS)
    want = fixture_rows()
    assert np.array_equal(got[:, :3], want[:, :3]), "the fixture's patch is not the sampler's"
    assert np.abs(got - want).max() < 1e-6, "serving_inputs changed: regenerate with --write, then cargo test"


if __name__ == "__main__":
    if "--write" in sys.argv:
        fixture_rows().tofile(FIXTURE)
        print(f"wrote {FIXTURE}")
