"""The training step's optimiser and clipping against torch's own: bit-identical updates, and no
torch._dynamo import (in a fresh interpreter)."""

import subprocess
import sys

import torch
from torch import nn

from carf_train.optim import FusedAdamW, clip_grad_norm

torch.set_num_threads(1)


def _model(seed: int) -> nn.Module:
    torch.manual_seed(seed)
    return nn.Sequential(nn.Linear(6, 16), nn.SiLU(), nn.LayerNorm(16), nn.Linear(16, 3))


def test_fused_adamw_and_clipping_equal_torch_bit_for_bit():
    ours, ref = _model(0), _model(0)
    opt = FusedAdamW(ours.parameters(), lr=1e-2, weight_decay=1e-2)
    ref_opt = torch.optim.AdamW(ref.parameters(), lr=1e-2, weight_decay=1e-2, fused=True)
    gen = torch.Generator().manual_seed(1)
    for step in range(6):
        x = torch.randn(8, 6, generator=gen) * (10.0 if step % 2 else 0.1)  # some steps clip, some not
        norms = []
        for model, o, clip in ((ours, opt, clip_grad_norm), (ref, ref_opt, nn.utils.clip_grad_norm_)):
            o.zero_grad()
            model(x).pow(2).mean().backward()
            norms.append(clip(model.parameters(), 1.0))
            o.step()
        assert torch.equal(norms[0], norms[1])
        for a, b in zip(ours.parameters(), ref.parameters(), strict=True):
            assert torch.equal(a, b), step
    assert any(n > 1.0 for n in norms)  # the clipping was exercised


def test_a_parameter_without_a_gradient_is_left_alone():
    m = _model(0)
    opt = FusedAdamW(m.parameters(), lr=1e-2, weight_decay=0.1)
    before = m[3].weight.detach().clone()
    m[0](torch.randn(2, 6)).sum().backward()  # only the first layer gets gradients
    opt.step()
    assert torch.equal(m[3].weight, before) and opt.steps[-1].item() == 0.0 and opt.steps[0].item() == 1.0


def test_building_the_trainer_does_not_import_dynamo():
    code = ("import sys; from carf_train.train import FlowModel; from carf_train.config import TrainConfig; "
            "from carf_train.optim import FusedAdamW; from carf_train.ema import EMA; "
            "m = FlowModel(TrainConfig(hidden=8, blocks=1), 4, 2); o = FusedAdamW(m.parameters(), 1e-3, 0.0); "
            "EMA(m, 0.9); print('torch._dynamo' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
