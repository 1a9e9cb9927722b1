"""Shapes and parameter counts of the paper's nets, and that a checkpoint config rebuilds them."""

import pytest
import torch

from server.learn.models import PAPER_PARAMS, build_model, config_dict, count_params, forward, make_config


@pytest.mark.parametrize("arch,expected", [("netconemb", 83_906_625), ("netgated", 22_067_827)])
def test_full_size_param_counts_match_paper(arch: str, expected: int) -> None:
    model = build_model(arch)
    n = count_params(model)
    assert n == expected  # the derivation in docs/learning.md
    assert abs(n - PAPER_PARAMS[arch]) / PAPER_PARAMS[arch] < 0.005


def test_full_size_forward_shapes() -> None:
    torch.manual_seed(0)
    rgb, depth = torch.randn(2, 3, 240, 240), torch.randn(2, 1, 240, 240)
    with torch.no_grad():
        omega, gates = forward(build_model("netgated"), rgb, depth)
        assert omega.shape == (2,) and gates is not None and gates.shape == (2, 2)
        assert bool(((gates > 0) & (gates < 1)).all())  # sigmoid gates
        omega2, none = forward(build_model("netconemb"), rgb, depth)
        assert omega2.shape == (2,) and none is None


def test_branch_flatten_sizes() -> None:
    m = build_model("netconemb")
    assert m.rgb_branch(torch.zeros(1, 3, 240, 240)).shape == (1, 15 * 15 * 64)
    g = build_model("netgated")
    assert g.depth_branch(torch.zeros(1, 1, 240, 240)).shape == (1, 15 * 15 * 32)
    assert g.rgb_embed.out_features == 1440 and g.head[0].in_features == 1440


def test_gates_scale_the_embeddings() -> None:
    """Forcing a gate to zero removes its modality's influence on the output."""
    torch.manual_seed(0)
    g = build_model("netgated", make_config("netgated", "tiny", gate_activation="none")).eval()
    with torch.no_grad():
        g.gate[-1].weight.zero_()
        g.gate[-1].bias.copy_(torch.tensor([1.0, 0.0]))  # w_rgb = 1, w_depth = 0
        rgb = torch.randn(1, 3, 240, 240)
        a, w = g(rgb, torch.randn(1, 1, 240, 240))
        b, _ = g(rgb, torch.randn(1, 1, 240, 240))
    assert torch.allclose(w, torch.tensor([[1.0, 0.0]]))
    assert torch.allclose(a, b)


@pytest.mark.parametrize("arch", ["netconemb", "netgated"])
def test_config_roundtrip(arch: str) -> None:
    m = build_model(arch, make_config(arch, "tiny"))
    again = build_model(arch, config_dict(m))
    assert config_dict(again) == config_dict(m)
    again.load_state_dict(m.state_dict())


def test_unknown_names_are_rejected() -> None:
    with pytest.raises(ValueError):
        make_config("resnet")
    with pytest.raises(ValueError):
        build_model("netgated", make_config("netgated", "tiny", gate_activation="tanh"))


def test_pool_before_relu_equals_the_papers_order() -> None:
    """The branch runs conv -> pool -> ReLU; it must equal the paper's conv -> ReLU -> pool exactly."""
    torch.manual_seed(0)
    g = build_model("netgated", make_config("netgated", "tiny"))
    x = torch.randn(2, 3, 240, 240)
    ref = x
    for conv in [m for m in g.rgb_branch if isinstance(m, torch.nn.Conv2d)]:
        ref = torch.nn.functional.max_pool2d(torch.relu(conv(ref)), 2)
    assert torch.equal(g.rgb_branch(x), ref.flatten(1))
