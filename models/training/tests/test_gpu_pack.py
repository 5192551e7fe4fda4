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
    assert counts == {"abc": 1, "val": 1, "brep": 3, "synth": 0, "sheets": 0, "dense": 0}
    back = gpu_pack.load(path)
    assert [len(back[g]) for g in gpu_pack.GROUPS] == [1, 1, 3, 0, 0, 0]
    for g in groups:
        for got, want in zip(back[g], groups[g]):
            extent = np.ptp(want["points"], 0)
            assert np.all(np.abs(got["points"] - want["points"]) <= extent / 65535 + 1e-4)
            cos = (got["normals"] * want["normals"]).sum(1)
            assert cos.min() > np.cos(np.radians(1.0)) and np.allclose(np.linalg.norm(got["normals"], axis=1), 1)
            assert np.array_equal(got["sharp"], want["sharp"]) and got["h"] == want["h"]


def test_every_group_and_the_summary_round_trip_and_an_old_pack_still_loads(tmp_path):
    groups = {g: [_cloud(300 + i, i)] for i, g in enumerate(gpu_pack.GROUPS)}
    path = str(tmp_path / "pack.npz")
    assert gpu_pack.write(path, groups, summary=["abc: 1 of 1"]) == {g: 1 for g in gpu_pack.GROUPS}
    back = gpu_pack.load(path)
    assert all(len(back[g][0]["points"]) == len(groups[g][0]["points"]) for g in gpu_pack.GROUPS)
    assert gpu_pack.counts(path) == {g: 1 for g in gpu_pack.GROUPS} and gpu_pack.summary(path) == ["abc: 1 of 1"]
    old = str(tmp_path / "old.npz")  # the layout of a pack of abc, val and brep only, no summary
    np.savez(old, **{f"{g}/0/{k}": v for g in ("abc", "val", "brep") for k, v in gpu_pack.encode(groups[g][0]).items()})
    back = gpu_pack.load(old)
    assert [len(back[g]) for g in gpu_pack.GROUPS] == [1, 1, 1, 0, 0, 0] and gpu_pack.summary(old) == []


def test_the_shared_groups_are_seeded_subsets_in_proportion_to_their_weights_within_the_budget():
    sizes = {"abc": [100] * 4, "val": [100] * 2, "brep": [10] * 200, "synth": [5] * 20, "sheets": [20] * 100,
             "dense": [50] * 12}
    weights = {"brep": 0.3, "synth": 0.1, "sheets": 0.1, "dense": 0.0}
    budget = 600 + 2000
    a = gpu_pack.choose(sizes, weights, budget, seed=0)
    assert a == gpu_pack.choose(sizes, weights, budget, seed=0) and a != gpu_pack.choose(sizes, weights, budget, seed=1)
    used = {g: sum(sizes[g][i] for i in a[g]) for g in a}
    assert sum(used.values()) <= budget - 600 and a["dense"] == []
    assert sorted(a["synth"]) == list(range(20))  # the whole pool fits its part; what it leaves goes to the others
    for g in ("brep", "sheets"):  # the 1900 bytes synth leaves, 3 : 1, each to within one of its clouds
        room = 1900 * weights[g] / 0.4
        assert room - sizes[g][0] < used[g] <= room
    assert len(set(a["brep"])) == len(a["brep"]) and a["brep"] != sorted(a["brep"])  # random, not pool order


def test_train_reads_the_groups_from_a_pack_and_a_group_it_lacks_is_an_error(tmp_path, capsys):
    import pytest
    import train

    groups = {g: [_cloud(400, i), _cloud(400, i + 10)] for i, g in enumerate(gpu_pack.GROUPS)}
    path = str(tmp_path / "pack.npz")
    gpu_pack.write(path, groups, summary=["recipe test"])
    ap = train.argument_parser()
    a = ap.parse_args(["--arch", "ga", "--pack", path, "--P", "64", "--synth-weight", "0.1", "--brep-weight", "0.2",
                       "--sheets-weight", "0.1", "--dense", "0.1"])
    _, val, clouds, w, tag, *_ = train.training_data(a)
    assert len(val) == 2 and len(clouds) == 10 and tag.startswith("2@0.50+2@0.10+2@0.20+2@0.10+2@0.10")
    assert "pack: recipe test" in capsys.readouterr().out
    assert train.missing_data(a) == []
    del groups["sheets"]
    gpu_pack.write(path, groups)
    assert any("--sheets-weight" in m for m in train.missing_data(a))
    with pytest.raises(SystemExit, match="holds no clouds of a group asked for: --sheets-weight"):
        train.training_data(a)
