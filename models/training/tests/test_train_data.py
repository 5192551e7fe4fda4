"""train.py's data groups: a group asked for whose cache is missing stops the run with the command that builds it,
rather than training on the ABC parts alone under the same flags."""

import pytest

import brep_pool
import synth
import train


def test_missing_synthetic_shapes_name_their_command(tmp_path, monkeypatch):
    monkeypatch.setattr(synth, "SYNTH_DIR", str(tmp_path))
    with pytest.raises(SystemExit, match="synth.py"):
        train.synth_clouds("train")


@pytest.mark.parametrize("family, command", [("parts", "brep_parts.py --seeds"), ("sheets", "--family sheets")])
def test_an_empty_brep_pool_names_its_command(family, command, monkeypatch):
    monkeypatch.setattr(brep_pool, "load_split", lambda *args, **kwargs: [])
    with pytest.raises(SystemExit, match=command):
        train.brep_clouds("train", family=family)
