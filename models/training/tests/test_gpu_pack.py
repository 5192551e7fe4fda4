import numpy as np

import gpu_pack


def _cloud(n, seed):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3)) * [3.0, 1.0, 0.2] + 100.0
    nn = rng.normal(size=(n, 3))
    return {"points": p.astype(np.float32), "normals": (nn / np.linalg.norm(nn, axis=1, keepdims=True)).astype(np.float32),
            "sharp": rng.random(n) < 0.1, "h": 0.01}


def test_packed_clouds_come_back_within_their_quantisation(tmp_path):
    groups = {"abc": [_cloud(1000, 1)], "val": [_cloud(500, 2)], "brep": [_cloud(2000, s) for s in range(3, 8)]}
    one = gpu_pack.encoded_bytes(gpu_pack.encode(groups["brep"][0]))
    fixed = sum(gpu_pack.encoded_bytes(gpu_pack.encode(c)) for c in groups["abc"] + groups["val"])
    path = str(tmp_path / "pack.npz")
    counts = gpu_pack.write(path, groups, fixed + 3 * one)  # room for three of the five B-rep clouds
    assert counts == {"abc": 1, "val": 1, "brep": 3}
    back = gpu_pack.load(path)
    assert [len(back[g]) for g in gpu_pack.GROUPS] == [1, 1, 3]
    for g in gpu_pack.GROUPS:
        for got, want in zip(back[g], groups[g]):
            extent = np.ptp(want["points"], 0)
            assert np.all(np.abs(got["points"] - want["points"]) <= extent / 65535 + 1e-4)
            cos = (got["normals"] * want["normals"]).sum(1)
            assert cos.min() > np.cos(np.radians(1.0)) and np.allclose(np.linalg.norm(got["normals"], axis=1), 1)
            assert np.array_equal(got["sharp"], want["sharp"]) and got["h"] == want["h"]
