"""BEV encoder: resolution and orientation kept, basic block against torchvision's."""

import pytest
import torch
from torchvision.models.resnet import BasicBlock as TorchvisionBasicBlock

from bevkit.models import BasicBlock, BEVEncoder


@pytest.mark.parametrize("size", [(200, 200), (50, 70), (37, 41)])
def test_keeps_the_grid_size(size):
    encoder = BEVEncoder(16, width=8).eval()
    with torch.no_grad():
        out = encoder(torch.rand(2, 16, *size))
    assert out.shape == (2, 8, *size)
    assert encoder.out_channels == 8


def test_output_is_local_and_not_flipped():
    """An input change at one cell changes the output around that cell, not at mirrored places."""
    torch.manual_seed(0)
    encoder = BEVEncoder(4, width=8).eval()
    base = torch.rand(1, 4, 200, 200)
    bumped = base.clone()
    bumped[0, :, 20, 150] += 5.0
    with torch.no_grad():
        change = (encoder(bumped) - encoder(base)).abs().sum(dim=1)[0]
    row, col = divmod(int(change.argmax()), 200)
    assert abs(row - 20) <= 4 and abs(col - 150) <= 4
    # Mirrored or transposed places stay untouched: the receptive field is local.
    for r, c in [(179, 150), (20, 49), (150, 20), (179, 49)]:
        assert change[r, c] == 0


def test_basic_block_matches_torchvision():
    torch.manual_seed(0)
    ours = BasicBlock(8, 16, stride=2).eval()
    downsample = torch.nn.Sequential(
        torch.nn.Conv2d(8, 16, 1, stride=2, bias=False), torch.nn.BatchNorm2d(16)
    )
    reference = TorchvisionBasicBlock(8, 16, stride=2, downsample=downsample).eval()
    state = {k.replace("shortcut.", "downsample."): v for k, v in ours.state_dict().items()}
    reference.load_state_dict(state)
    x = torch.rand(2, 8, 20, 20)
    with torch.no_grad():
        assert torch.allclose(ours(x), reference(x), atol=1e-6)
    identity_ours = BasicBlock(8, 8).eval()
    identity_ref = TorchvisionBasicBlock(8, 8).eval()
    identity_ref.load_state_dict(identity_ours.state_dict())
    with torch.no_grad():
        assert torch.allclose(identity_ours(x), identity_ref(x), atol=1e-6)


def test_width_scales_the_stages_and_gradients_flow():
    encoder = BEVEncoder(6, width=4, blocks_per_stage=3)
    assert len(encoder.down1) == 3 and encoder.down2[-1].conv2.out_channels == 16
    encoder(torch.rand(1, 6, 24, 24)).mean().backward()
    assert all(p.grad is not None for p in encoder.parameters())


def test_bad_input_raises():
    with pytest.raises(ValueError, match=r"\[B, 6, X, Y\]"):
        BEVEncoder(6)(torch.rand(1, 5, 10, 10))
    with pytest.raises(ValueError, match=">= 1"):
        BEVEncoder(6, width=0)
