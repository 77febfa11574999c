"""Adam over member-axis parameters, with a per-member step count and an update mask.

Adam is element-wise, so one optimiser over (E, ...) parameters is E independent optimisers. What
``torch.optim.Adam`` cannot do is skip some members in a step (members still in warm-up in an
ensemble) while advancing the others: ``step(mask)`` here updates only the members where ``mask``
is true, leaving the parameters, moments and step counts of the others untouched. Without a mask
it is the textbook Adam (Kingma & Ba 2015), the same as ``torch.optim.Adam`` with default options.

A parameter's leading axis is the member axis or a multiple of it: a parameter of leading size
``k * E`` (e.g. twin critics, k = 2) holds member e in rows ``e*k .. e*k + k - 1``.

Speed: the parameters must be consecutive views of one flat tensor (an EnsembleMLP's ``flat``,
which owns them; or a single contiguous tensor), and the optimiser keeps its moments and a
gradient buffer in flat tensors of the same layout, so a step is a handful of element-wise
kernels over one tensor instead of a dozen multi-tensor ops over every parameter.
``exp_avg``/``exp_avg_sq`` are lists of per-parameter tensors (views of the flat moments). Without a mask and while all members share one step count (always,
unless a masked step happened), the bias corrections are host floats, as in ``torch.optim.Adam``.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import torch


def shared_flat(params: Sequence[torch.Tensor]) -> torch.Tensor | None:
    """The flat tensor ``params`` are consecutive views of (e.g. an EnsembleMLP's ``flat``), else None."""
    p0 = params[0]
    if not all(p.is_contiguous() and p.dtype == p0.dtype and p.device == p0.device for p in params):
        return None
    ptr, size, off = p0.data_ptr(), p0.element_size(), 0
    base = p0.untyped_storage().data_ptr()
    for p in params:
        if p.data_ptr() != ptr + off * size or p.untyped_storage().data_ptr() != base:
            return None
        off += p.numel()
    flat = torch.empty(0, dtype=p0.dtype, device=p0.device)
    flat.set_(p0.untyped_storage(), p0.storage_offset(), (off,))
    return flat


class MemberExpander:
    """Spreads per-member factors over the flat concatenation of member-axis parameters.

    ``expand(f)`` maps factors ``f`` of shape (K, E) to (K, numel): element i of the flat buffer
    gets the factor of its member. A parameter of leading size k * E stores member e's values
    contiguously, so each parameter is one broadcasting copy (no index gather).
    """

    def __init__(self, params: Sequence[torch.Tensor], members: int):
        self.members = members
        self.sizes = [p.numel() // members for p in params]
        self.total = sum(p.numel() for p in params)
        self._buffers = {}

    def expand(self, factors: torch.Tensor) -> torch.Tensor:
        K, E = factors.shape
        key = (K, factors.dtype, factors.device)
        entry = self._buffers.get(key)
        if entry is None:
            buf = torch.empty(K, self.total, dtype=factors.dtype, device=factors.device)
            views, off = [], 0
            for c in self.sizes:
                views.append(buf[:, off:off + E * c].view(K, E, c))
                off += E * c
            entry = self._buffers[key] = (buf, views)
        buf, views = entry
        f = factors.unsqueeze(2)
        for v in views:
            v.copy_(f)
        return buf


# sqrt(0) takes a slow path on the x86 CPU we measured (about 20x a nonzero argument), and the
# second moment of a weight whose gradient has always been 0 (a dead ReLU unit) is exactly 0.
# Clamping to a tiny normal number first avoids it; sqrt(1e-37) ~ 3e-19 vanishes in
# denom = sqrt(v) / sqrt(1 - beta2^t) + eps (eps = 1e-8), so the Adam step is unchanged.
_SQRT_FLOOR = 1e-37


def _sqrt(v: torch.Tensor) -> torch.Tensor:
    return v.clamp(min=_SQRT_FLOOR).sqrt_()


class MemberAdam:
    def __init__(self, params: Iterable[torch.nn.Parameter], members: int, lr: float = 1e-3,
                 betas=(0.9, 0.999), eps: float = 1e-8):
        self.params = [p for p in params]
        self.members = members
        self.lr, (self.beta1, self.beta2), self.eps = lr, betas, eps
        dev = self.params[0].device
        for p in self.params:
            rows = p.shape[0] if p.dim() else 1
            if rows % members:
                raise ValueError(f"MemberAdam: a parameter of shape {tuple(p.shape)} has no leading member axis "
                                 f"of {members} (or a multiple of it)")
        self.flat = shared_flat(self.params)
        if self.flat is None:
            raise ValueError("MemberAdam: the parameters must be consecutive views of one flat tensor "
                             "(an EnsembleMLP's parameters, or a single contiguous tensor)")
        total = self.flat.numel()
        self._exp_avg = torch.zeros(total, device=dev, dtype=self.flat.dtype)
        self._exp_avg_sq = torch.zeros(total, device=dev, dtype=self.flat.dtype)
        self.exp_avg = self._views(self._exp_avg)
        self.exp_avg_sq = self._views(self._exp_avg_sq)
        # a flat gradient buffer and its per-parameter views, for gradients computed by hand
        self.grad_flat = torch.zeros(total, device=dev, dtype=self.flat.dtype)
        self.grad_views = self._views(self.grad_flat)
        self.steps = torch.zeros(members, device=dev)
        self._expander = MemberExpander(self.params, members)
        self._host_t = 0  # the common step count of all members while known on the host, else None

    def _views(self, flat: torch.Tensor) -> list:
        out, off = [], 0
        for p in self.params:
            n = p.numel()
            out.append(flat[off:off + n].view(p.shape))
            off += n
        return out

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self, mask: torch.Tensor | None = None, grads: Sequence[torch.Tensor] | None = None) -> None:
        """One Adam step of the members where ``mask`` (all without a mask).

        ``grads`` (optional) replaces reading ``p.grad``: one tensor per parameter (e.g. the result
        of ``torch.autograd.grad``), or one flat tensor of all of them (e.g. ``self.grad_flat``,
        filled through ``self.grad_views``).
        """
        if grads is None:
            grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in self.params]
        if isinstance(grads, torch.Tensor):
            g = grads.reshape(-1)
        elif len(grads) == 1:
            g = grads[0].reshape(-1)
        else:
            g = torch.cat([gr.reshape(-1) for gr in grads])
        b1, b2 = self.beta1, self.beta2
        v, m1, p = self._exp_avg_sq, self._exp_avg, self.flat
        if mask is None:
            self.steps += 1
            m1.lerp_(g, 1 - b1)
            v.mul_(b2).addcmul_(g, g, value=1 - b2)
            if self._host_t is not None:
                self._host_t += 1
                t = self._host_t
                step_size = self.lr / (1 - b1 ** t)
                bc2_sqrt = (1 - b2 ** t) ** 0.5
                denom = _sqrt(v).div_(bc2_sqrt).add_(self.eps)
                p.addcdiv_(m1, denom, value=-step_size)
                return
            w = None
        else:
            self._host_t = None
            w = mask.to(self.steps.dtype).reshape(-1)
            self.steps += w
        # every member masked in: mask * factor is the factor itself, the same for every member in
        # the moments' weights, so those are scalars (bit-identical to the per-element weights)
        every = w is not None and bool(mask.all())
        t = self.steps.clamp(min=1)
        step_size = -self.lr / (1 - b1 ** t)  # (E,)
        bc2_sqrt = torch.sqrt(1 - b2 ** t)
        if w is None or every:
            factors = torch.stack([step_size, bc2_sqrt])
        else:
            factors = torch.stack([step_size * w, bc2_sqrt, w * (1 - b1), w * (1 - b2)])
        f = self._expander.expand(factors) if self.members > 1 else factors.view(-1, 1)
        if every:
            m1.lerp_(g, 1 - b1)
            v.lerp_(g * g, 1 - b2)
        elif w is not None:
            # moment <- moment + mask * (target - moment): untouched where mask is 0
            m1.lerp_(g, f[2])
            v.lerp_(g * g, f[3])
        denom = _sqrt(v).div_(f[1]).add_(self.eps)
        p.add_(m1.div(denom).mul_(f[0]))

    def state_dict(self) -> dict:
        return {"exp_avg": [t.clone() for t in self.exp_avg], "exp_avg_sq": [t.clone() for t in self.exp_avg_sq],
                "steps": self.steps.clone(), "lr": self.lr, "host_t": self._host_t}

    def load_state_dict(self, state: dict) -> None:
        for dst, src in zip(self.exp_avg + self.exp_avg_sq, state["exp_avg"] + state["exp_avg_sq"]):
            dst.copy_(src)
        self.steps.copy_(state["steps"])
        self.lr = state["lr"]
        s = self.steps.tolist()
        if "host_t" in state:
            self._host_t = state["host_t"]
        else:
            self._host_t = int(s[0]) if all(x == s[0] for x in s) and float(s[0]).is_integer() else None
