"""``invrender.fit.adam.Adam`` against ``torch.optim.Adam``: the same parameters to the
last bit over steps with changing and zero learning rates, parameters without a
gradient, several groups, and state dicts read across the two."""

from __future__ import annotations

import copy
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from invrender.fit.adam import Adam

ROOT = Path(__file__).resolve().parents[1]


def _params(seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    shapes = [(1, 3, 16, 16), (1, 1, 8, 8), (5,), (2, 3)]
    return [torch.randn(s, generator=g).requires_grad_(True) for s in shapes]


def _groups(params: list[torch.Tensor]) -> list[dict]:
    return [{"params": params[:2], "factor": 1.0},
            {"params": params[2:3], "factor": 0.3, "delay": 4},
            {"params": params[3:], "lr": 0.5, "betas": (0.8, 0.99), "eps": 1e-6}]


def _run(opt, params: list[torch.Tensor], steps: range, seed: int = 9) -> None:
    for t in steps:
        g = torch.Generator().manual_seed(seed + t)
        opt.zero_grad(set_to_none=True)
        loss = sum((p * torch.randn(p.shape, generator=g)).sum() + (p ** 2).sum() * 0.1
                   for i, p in enumerate(params) if not (i == 1 and t % 3 == 0))
        loss.backward()  # params[1] has no gradient every third step
        for k, group in enumerate(opt.param_groups):
            if k < 2:
                group["lr"] = 0.0 if (k == 1 and t < 4) else group["factor"] * 0.05 / (1 + t)
        opt.step()


def test_adam_moves_the_parameters_as_torch_does():
    ours, theirs = _params(0), _params(0)
    a, b = Adam(_groups(ours), lr=0.05), torch.optim.Adam(_groups(theirs), lr=0.05)
    _run(a, ours, range(25))
    _run(b, theirs, range(25))
    for p, q in zip(ours, theirs, strict=True):
        assert torch.equal(p, q)
    sa, sb = a.state_dict(), b.state_dict()
    assert sa["state"].keys() == sb["state"].keys()
    for i in sa["state"]:
        for key in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(sa["state"][i][key], sb["state"][i][key])
    assert sa["param_groups"] == sb["param_groups"]


@pytest.mark.parametrize("direction", ["torch_to_ours", "ours_to_torch"])
def test_state_dicts_load_across_the_two(direction):
    """A checkpoint written by one optimiser resumes in the other on the same path."""
    first, rest = range(10), range(10, 20)
    ref = _params(1)
    opt = torch.optim.Adam(_groups(ref), lr=0.05)
    _run(opt, ref, range(20))
    src_cls, dst_cls = ((torch.optim.Adam, Adam) if direction == "torch_to_ours"
                        else (Adam, torch.optim.Adam))
    params = _params(1)
    src = src_cls(_groups(params), lr=0.05)
    _run(src, params, first)
    saved = copy.deepcopy(src.state_dict())
    moved = [p.detach().clone().requires_grad_(True) for p in params]
    dst = dst_cls(_groups(moved), lr=0.05)
    dst.load_state_dict(saved)
    _run(dst, moved, rest)
    for p, q in zip(moved, ref, strict=True):
        assert torch.equal(p, q)
    assert dst.param_groups[1]["delay"] == 4


def test_loaded_state_is_a_copy_and_bad_input_is_refused():
    params = _params(2)
    opt = Adam(_groups(params), lr=0.05)
    _run(opt, params, range(3))
    saved = opt.state_dict()
    other = Adam(_groups([p.detach().clone().requires_grad_(True) for p in params]), lr=0.05)
    other.load_state_dict(saved)
    other.state[next(iter(other.state))]["exp_avg"].add_(1.0)
    assert not torch.equal(saved["state"][0]["exp_avg"],
                           other.state[next(iter(other.state))]["exp_avg"])
    with pytest.raises(ValueError, match="other parameter groups"):
        Adam([{"params": params}], lr=0.05).load_state_dict(saved)
    with pytest.raises(ValueError, match="more than one group"):
        Adam([{"params": params[:1]}, {"params": params[:1]}], lr=0.05)
    with pytest.raises(ValueError, match="lr >= 0"):
        Adam([{"params": params}], lr=-1.0)


def test_a_fit_imports_no_dynamo(synthetic_dataset, tmp_path):
    """Setting up a fit and running its steps (with the native kernel, which needs no
    compiler) does not import ``torch._dynamo``, which ``torch.optim``'s first call
    would."""
    from invrender.ops import texture_kernel

    if not texture_kernel.available():
        pytest.skip("the native extension is unavailable: the fit compiles its kernel")
    script = (
        "import sys\n"
        "from pathlib import Path\n"
        "from invrender.config import load_config\n"
        "from invrender.data.dataset import read_dataset\n"
        "from invrender.fit.loop import Fitter\n"
        "cfg = load_config(Path('configs/demo.yaml'), ['fit.stop.max_steps=3',\n"
        "                  'fit.stop.time_budget_s=0'])\n"
        f"f = Fitter(read_dataset(Path({str(synthetic_dataset)!r})), cfg.fit,\n"
        f"           Path({str(tmp_path / 'fit')!r}))\n"
        "f.run(progress=False)\n"
        "print('torch._dynamo' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-1] == "False"
