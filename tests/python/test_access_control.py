"""--api-key with clients nobody here wrote: tritonclient HTTP and gRPC send the key as a header, and
probes (grpc.health.v1, /v2/health/ready) need none."""

import grpc
import numpy as np
import pytest
import tritonclient.grpc as grpcclient
import tritonclient.http as httpclient
from grpc_health.v1 import health_pb2, health_pb2_grpc
from tritonclient.utils import InferenceServerException

from clouds import plane
from conftest import API_KEY

AUTH = {"Authorization": f"Bearer {API_KEY}"}


def test_http_client_needs_the_key(keyed_server):
    client = httpclient.InferenceServerClient(url=keyed_server.http)
    pts = plane(10).astype(np.float32)
    inp = httpclient.InferInput("points", list(pts.shape), "FP32")
    inp.set_data_from_numpy(pts, binary_data=True)
    with pytest.raises(InferenceServerException) as e:
        client.infer("pca", [inp])
    assert e.value.status() == "401", (e.value.status(), e.value)
    r = client.infer("pca", [inp], headers=AUTH)
    assert r.as_numpy("normals").shape == (len(pts), 3)
    assert client.is_server_ready()


def test_grpc_client_needs_the_key(keyed_server):
    client = grpcclient.InferenceServerClient(url=keyed_server.grpc)
    pts = plane(10).astype(np.float32)
    inp = grpcclient.InferInput("points", list(pts.shape), "FP32")
    inp.set_data_from_numpy(pts)
    with pytest.raises(InferenceServerException) as e:
        client.infer("pca", [inp])
    assert e.value.status() == "StatusCode.UNAUTHENTICATED", e.value
    r = client.infer("pca", [inp], headers={"authorization": f"Bearer {API_KEY}"})
    assert r.as_numpy("normals").shape == (len(pts), 3)
    assert client.is_server_ready()
    with grpc.insecure_channel(keyed_server.grpc) as ch:
        r = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""), timeout=10)
        assert r.status == health_pb2.HealthCheckResponse.SERVING
