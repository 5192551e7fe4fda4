"""train.attention_loss: trained on it alone, layer 1's selection keeps the two sides of a thin plate apart, where
the plain xyz kNN mixes them."""
import torch

from nets import GeoNet, normalize_patch
from pca_features import knn
from train import attention_loss, opposite_share, parameter_groups


def plate():
    """Two 16 x 16 grids half a grid step apart, the normals pointing out of the plate; [1, 512, 3] each."""
    g = torch.stack(torch.meshgrid(torch.arange(16.0), torch.arange(16.0), indexing="ij"), -1).reshape(-1, 2)
    side = lambda z: torch.cat([g, torch.full((256, 1), z)], -1)  # noqa: E731
    x = torch.cat([side(0.0), side(0.5)]).unsqueeze(0)
    n = torch.zeros_like(x)
    n[0, :256, 2], n[0, 256:, 2] = -1.0, 1.0
    return x, n


def test_the_loss_teaches_layer_one_to_pick_its_own_side():
    torch.manual_seed(0)
    x, n = plate()
    net = GeoNet("ga", multiscale=True, offsets=True).eval()
    attention = net.ec1.ga
    plain = opposite_share(knn(normalize_patch(x), 16), n)
    opt = torch.optim.Adam(attention.parameters(), lr=1e-2)
    # The floor: the uniform choice of a side's candidates, about half of the 32 (log 16).
    floor = float(torch.log(torch.tensor(16.0)))
    first = float(attention_loss(net, x, n).detach())
    for _ in range(60):
        loss = attention_loss(net, x, n)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(attention_loss(net, x, n)) - floor < 0.3 * (first - floor)
    chosen = []  # layer 1's top-k over the whole patch, as the trunk runs it
    hook = attention.register_forward_hook(lambda m, i, o: chosen.append(o[0]))
    with torch.no_grad():
        net(x)
    hook.remove()
    assert plain > 0.3 and opposite_share(chosen[0], n) < 0.5 * plain


def test_points_without_a_mixed_neighbourhood_add_nothing():
    x, n = plate()
    one_side = x[:, :256], n[:, :256]
    net = GeoNet("ga", multiscale=True, offsets=True)
    assert float(attention_loss(net, *one_side)) == 0.0
    w = torch.zeros(1, 512)
    assert float(attention_loss(net, x, n, w)) == 0.0


def test_the_attention_has_its_own_learning_rate_when_asked():
    net = GeoNet("ga", multiscale=True, offsets=True)
    params = list(net.parameters())
    assert [g["lr_scale"] for g in parameter_groups(net, params)] == [1.0]
    rest, attention = parameter_groups(net, params, 20.0)
    assert attention["lr_scale"] == 20.0 and len(rest["params"]) + len(attention["params"]) == len(params)
    assert {id(p) for p in attention["params"]} == {id(p) for p in net.ec1.ga.parameters()}
