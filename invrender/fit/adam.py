"""Adam (Kingma & Ba, "Adam: A Method for Stochastic Optimization", ICLR 2015) over the
fit's parameter groups.

The update is ``torch.optim.Adam``'s single-tensor one (its default for CPU tensors),
operation for operation, so a fit moves its parameters to the same last bit; the state
dict has ``torch.optim``'s format, so a checkpoint written by either loads in the other.
It exists because ``torch.optim``'s first call imports ``torch._dynamo`` (about 1.5 s
of Python on a 2-core machine, a sixth of a cold start), which a fit without a compiled
kernel never needs. No weight decay, AMSGrad or maximisation: the fit uses none.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import torch

__all__ = ["Adam"]

#: What ``torch.optim.Adam`` keeps in every parameter group besides ``params``, ``lr``,
#: ``betas`` and ``eps`` (written to the state dict so that torch's optimiser reads it).
_TORCH_GROUP_KEYS = {"weight_decay": 0.0, "amsgrad": False, "maximize": False,
                     "foreach": None, "capturable": False, "differentiable": False,
                     "fused": None, "decoupled_weight_decay": False}


class Adam:
    """Adam over parameter groups (``[{"params": [...], **options}]``; ``lr``, ``betas``
    and ``eps`` per group, the arguments' values where a group has none; any other key,
    such as a learning-rate factor, is kept in the group as it is).

    ``m ← β₁ m + (1 − β₁) g``, ``v ← β₂ v + (1 − β₂) g²``,
    ``θ ← θ − lr / (1 − β₁ᵗ) · m / (√v / √(1 − β₂ᵗ) + ε)``; a parameter without a
    gradient is left alone (its step count too), one with a zero learning rate still
    updates its moments, as in ``torch.optim.Adam``.
    """

    def __init__(self, groups: Iterable[Mapping[str, Any]], lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        if lr < 0 or eps < 0 or not (0 <= betas[0] < 1 and 0 <= betas[1] < 1):
            raise ValueError(f"Adam needs lr >= 0, eps >= 0 and betas in [0, 1), got "
                             f"lr={lr}, betas={betas}, eps={eps}")
        self.defaults = {"lr": lr, "betas": tuple(betas), "eps": eps}
        self.param_groups: list[dict[str, Any]] = []
        seen: set[int] = set()
        for g in groups:
            params = list(g["params"])
            if any(id(p) in seen for p in params):
                raise ValueError("a parameter appears in more than one group")
            seen.update(id(p) for p in params)
            self.param_groups.append({**self.defaults, **g, "params": params})
        self.state: dict[torch.Tensor, dict[str, torch.Tensor]] = {}

    def zero_grad(self, set_to_none: bool = True) -> None:
        for group in self.param_groups:
            for p in group["params"]:
                if p.grad is None:
                    continue
                if set_to_none:
                    p.grad = None
                else:
                    p.grad.detach_().zero_()

    @torch.no_grad()
    def step(self) -> None:
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            lr, eps = group["lr"], group["eps"]
            for p in group["params"]:
                if p.grad is None:
                    continue
                state = self.state.get(p)
                if state is None:
                    state = self.state[p] = {
                        "step": torch.tensor(0.0, dtype=torch.float32, device="cpu"),
                        "exp_avg": torch.zeros_like(p, memory_format=torch.preserve_format),
                        "exp_avg_sq": torch.zeros_like(p, memory_format=torch.preserve_format)}
                grad, exp_avg, exp_avg_sq = p.grad, state["exp_avg"], state["exp_avg_sq"]
                state["step"] += 1
                exp_avg.lerp_(grad, 1 - beta1)
                exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
                t = state["step"].item()
                step_size = lr / (1 - beta1 ** t)
                denom = (exp_avg_sq.sqrt() / (1 - beta2 ** t) ** 0.5).add_(eps)
                p.addcdiv_(exp_avg, denom, value=-step_size)

    def state_dict(self) -> dict[str, Any]:
        """``{"state": {index: {"step", "exp_avg", "exp_avg_sq"}}, "param_groups": [...]}``
        with the parameters numbered across the groups in order, as ``torch.optim``
        writes it (the tensors are the live state: copy it to keep a snapshot)."""
        groups: list[dict[str, Any]] = []
        state: dict[int, dict[str, torch.Tensor]] = {}
        n = 0  # a parameter is in one group only (__init__)
        for group in self.param_groups:
            ids = list(range(n, n + len(group["params"])))
            n += len(ids)
            state.update((i, self.state[p]) for i, p in zip(ids, group["params"], strict=True)
                         if p in self.state)
            groups.append({**_TORCH_GROUP_KEYS,
                           **{k: v for k, v in group.items() if k != "params"},
                           "params": ids})
        return {"state": state, "param_groups": groups}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        """Load a state dict of this optimiser or of ``torch.optim.Adam`` over the same
        groups (sizes checked); the groups take the saved options (``lr``, factors, …)
        and the state is copied (the given dict is not aliased)."""
        saved = state_dict["param_groups"]
        if len(saved) != len(self.param_groups) or any(
                len(s["params"]) != len(g["params"])
                for s, g in zip(saved, self.param_groups, strict=True)):
            raise ValueError("the saved optimiser state has other parameter groups than "
                             "this fit (a checkpoint of another configuration?)")
        by_index: dict[int, torch.Tensor] = {}
        groups = []
        for s, g in zip(saved, self.param_groups, strict=True):
            by_index.update(zip(s["params"], g["params"], strict=True))
            groups.append({**{k: v for k, v in s.items()
                              if k != "params" and k not in _TORCH_GROUP_KEYS},
                           "params": g["params"]})
        self.param_groups = groups
        self.state = {}
        for i, st in state_dict["state"].items():
            p = by_index[int(i)]
            self.state[p] = {
                "step": st["step"].detach().to("cpu", torch.float32).clone(),
                "exp_avg": st["exp_avg"].detach().to(p.device, p.dtype).clone(),
                "exp_avg_sq": st["exp_avg_sq"].detach().to(p.device, p.dtype).clone()}
