"""geoattn-client as a package: the copy under test is the installed one and matches the source, the
shipped gRPC stubs match proto/, and `pip install ./clients/python` into a fresh virtual environment
gives a client that runs the README's example against the release binary."""

import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np

import geoattn_client
from conftest import REPO

CLIENT = REPO / "clients" / "python"
SOURCE = CLIENT / "src" / "geoattn_client"


def test_installed_copy_matches_the_source():
    """The tests run against what `pip install ./clients/python` installed (scripts/setup.sh does it);
    a stale install would test old code."""
    installed = Path(geoattn_client.__file__).parent
    assert installed != SOURCE, "imported from the source tree, not an installed copy"
    version = tomllib.loads((CLIENT / "pyproject.toml").read_text())["project"]["version"]
    assert geoattn_client.__version__ == version
    stale = [str(f.relative_to(SOURCE)) for f in SOURCE.rglob("*") if f.suffix in (".py", ".pyi", ".typed")
             and "__pycache__" not in f.parts
             and (not (installed / f.relative_to(SOURCE)).exists()
                  or (installed / f.relative_to(SOURCE)).read_bytes() != f.read_bytes())]
    stale += [str(f.relative_to(installed)) for f in installed.rglob("*.py")
              if "__pycache__" not in f.parts and not (SOURCE / f.relative_to(installed)).exists()]
    assert not stale, f"installed copy differs from the source in {stale}: run pip install ./clients/python"


def test_shipped_grpc_stubs_match_proto():
    run = subprocess.run([sys.executable, str(CLIENT / "scripts" / "generate_stubs.py"), "--check"],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr


def readme_example():
    """The README's three-line example (the first python block that makes a Client)."""
    readme = (CLIENT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    example = next(b for b in blocks if "Client(" in b)
    assert len(example.strip().splitlines()) == 3, example
    return example


def test_fresh_venv_install_runs_the_readme_example(server, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    # A copy, so that the in-tree build leaves nothing in the repository.
    source = tmp_path / "geoattn-client"
    shutil.copytree(CLIENT, source, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    pip = subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check",
                          str(source)], capture_output=True, text=True, timeout=600)
    assert pip.returncode == 0, pip.stdout + pip.stderr

    rng = np.random.default_rng(3)
    pts = rng.normal(size=(2000, 3))
    pts /= np.linalg.norm(pts, axis=1, keepdims=True)
    from geoattn_client import write_ply

    write_ply(tmp_path / "scan.ply", pts)
    example = (readme_example()
               .replace("http://localhost:8080", f"http://{server.http}")
               .replace('"scan.ply"', repr(str(tmp_path / "scan.ply"))))
    check = example + (
        "import numpy as np\n"
        "assert prediction.normals.shape == (2000, 3) and prediction.normals.dtype == np.float32\n"
        "assert prediction.sharp.shape == (2000,) and prediction.sharp.dtype == bool\n"
        "print(prediction.model)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    run = subprocess.run([str(python), "-c", check], capture_output=True, text=True, timeout=300,
                         cwd=tmp_path, env=env)
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.stdout.strip() == "ga"
