"""forcediff's ResNet-18 against torchvision's (the oracle): same state dict, same random draws,
same outputs; and building an encoder never imports torchvision."""

import subprocess
import sys

import pytest
import torch
import torchvision

from forcediff.model.resnet import resnet18


def test_state_dict_keys_shapes_and_seeded_weights_equal_torchvisions():
    torch.manual_seed(7)
    ours = resnet18()
    after_ours = torch.rand(4)
    torch.manual_seed(7)
    ref = torchvision.models.resnet18(weights=None)
    after_ref = torch.rand(4)
    a, b = ours.state_dict(), ref.state_dict()
    assert list(a) == list(b)
    for k in b:
        assert a[k].shape == b[k].shape and a[k].dtype == b[k].dtype, k
        assert torch.equal(a[k], b[k]), f"{k}: seeded initialisation differs"
    assert torch.equal(after_ours, after_ref)   # the same number of random draws
    assert [n for n, _ in ours.named_children()] == [n for n, _ in ref.named_children()]


@pytest.mark.parametrize("train", [False, True])
def test_forward_equals_torchvision_with_its_weights(train):
    torch.manual_seed(0)
    ref = torchvision.models.resnet18(weights=None)
    with torch.no_grad():   # non-trivial BatchNorm statistics and affine parameters
        for m in ref.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.1)
    ours = resnet18()
    ours.load_state_dict(ref.state_dict())
    ours.train(train), ref.train(train)
    x = torch.randn(3, 3, 64, 48)
    with torch.no_grad():
        assert torch.equal(ours(x), ref(x))
    if train:   # BatchNorm's running statistics moved the same way
        for (k, v), (_, w) in zip(ours.state_dict().items(), ref.state_dict().items()):
            assert torch.equal(v, w), k


def test_building_and_running_the_encoders_imports_no_torchvision():
    code = ("import sys, torch\n"
            "from forcediff.model.vision import ResNet18Encoder\n"
            "enc = ResNet18Encoder(input_size=(32, 32)).eval()\n"
            "enc(torch.rand(1, 3, 32, 32))\n"
            "print('torchvision' in sys.modules, 'torch._dynamo' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
