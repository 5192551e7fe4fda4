"""geoattn-client's error classes against the server's own list of error kinds, and the server's size limits
as typed errors over both transports."""

import re

import numpy as np
import pytest

from conftest import REPO, _serve

from geoattn_client import (
    Client,
    GeoattnError,
    InvalidInputError,
    OverloadedError,
    RetryableError,
    ServerError,
    TooLargeError,
)
from geoattn_client.errors import _BY_KIND, error_for


def server_kinds():
    """Every error kind the server can put in an answer: `ErrorKind::as_str` in src/error.rs, and the kinds the
    connection layer answers before a request reaches the pipeline (src/api/connections.rs)."""
    source = (REPO / "src" / "error.rs").read_text()
    body = re.search(r"pub fn as_str\(self\) -> &'static str \{(.*?)\n    \}", source, flags=re.S)
    assert body, "ErrorKind::as_str not found in src/error.rs"
    kinds = re.findall(r'ErrorKind::\w+ => "(\w+)"', body.group(1))
    assert len(kinds) > 10
    connections = (REPO / "src" / "api" / "connections.rs").read_text()
    return kinds + re.findall(r'"kind": "(\w+)"', connections)


def test_every_server_kind_has_its_class():
    missing = [k for k in server_kinds() if k not in _BY_KIND]
    assert not missing, f"server error kinds without a client class: {missing} (add them to errors._BY_KIND)"


def test_classes_say_what_to_do():
    assert isinstance(error_for("non_finite", "m", status=422), ValueError)
    assert isinstance(error_for("overloaded", "m", status=429), RetryableError)
    assert isinstance(error_for("inference", "m", code="INTERNAL"), ServerError)
    e = error_for("timeout", "m", status=504)
    assert isinstance(e, RetryableError) and isinstance(e, TimeoutError)


def test_answers_without_a_kind_are_typed_by_status():
    """A proxy's 429 or a gRPC library refusal carries no geoattn kind; the status still types it, and a
    kind newer than this client falls back to its status's class."""
    assert isinstance(error_for(None, "slow down", status=429), OverloadedError)
    assert error_for(None, "bad gateway", status=502).kind == "internal"
    assert isinstance(error_for("some_future_kind", "m", status=400), InvalidInputError)
    assert error_for("some_future_kind", "m", status=400).kind == "some_future_kind"
    assert type(error_for("some_future_kind", "m")) is GeoattnError


@pytest.fixture(scope="module")
def small_limits():
    """2000 points a cloud, 40 kB a body or gRPC message (about 3300 points)."""
    yield from _serve("--max-points", "2000", "--max-body-bytes", "40000", "--grpc-max-message-bytes", "40000")


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_size_limits_are_typed(small_limits, transport):
    target = f"http://{small_limits.http}" if transport == "http" else f"grpc://{small_limits.grpc}"
    cloud = np.random.default_rng(0).uniform(size=(4000, 3))
    with Client(target) as c:
        with pytest.raises(TooLargeError) as e:
            c.predict(cloud[:2500], model="pca")
        assert e.value.kind == "too_many_points"
        with pytest.raises(TooLargeError) as e:
            c.predict(cloud, model="pca")  # 48 kB
        assert e.value.kind == "body_too_large"  # over HTTP's body limit or gRPC's message limit alike
        assert c.predict(cloud[:2000], model="pca").normals.shape == (2000, 3)
