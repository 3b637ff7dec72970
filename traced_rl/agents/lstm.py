"""A one-layer LSTM over ``[N, T]`` batches with episode resets, and hand-written BPTT.

Why not TorchRL's recurrent mode as is: it splits every row at its episode starts and runs
``nn.LSTM`` on a ``PackedSequence``. On CPU the backward of a packed LSTM slices its output
once per time step and each slice's backward materialises a zero gradient of the whole
packed batch, so one fwd+bwd over ``[16, 256]`` took 0.9 s, 70% of it in ``fill_``/``add_``
(docs/benchmarks.md). :class:`ResetLSTMFunction` instead keeps the batch dense, restarts
the state where an episode starts, and computes the backward with one loop of a few fused
ops per step; the weight gradients are single matmuls over all ``N·T`` steps afterwards.
It is exact: the same outputs and gradients as ``nn.LSTM`` run episode by episode
(tests/test_agents.py).

:class:`ResetLSTMModule` is a drop-in ``LSTMModule`` that uses it in recurrent mode (and the
parent's code for single steps, i.e. rollouts). Semantics match TorchRL's recurrent mode:
at ``t = 0`` and wherever ``is_init`` is set the state is the one stored in the batch (the
primer's zeros at a reset), elsewhere it is carried over from the previous step.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch.autograd.function import once_differentiable
from torchrl.modules import LSTMModule

__all__ = ["ResetLSTMFunction", "reset_lstm", "ResetLSTMModule"]


class ResetLSTMFunction(torch.autograd.Function):
    """``y, c = f(x, h0, c0, reset, W_ih, W_hh, b_ih, b_hh)``, time-major.

    Shapes: ``x [T, B, I]``; ``h0, c0 [T, B, H]`` (states used where ``reset`` is set; no
    gradient flows to them); ``reset bool[T, B]`` (``reset[0]`` must be all ``True``);
    weights as ``nn.LSTM``'s layer 0 (gate order i, f, g, o). Returns ``y [T, B, H]`` (the
    hidden state after each step) and ``c [T, B, H]`` (the cell state after each step; no
    gradient).

    ``low`` (``None`` or ``torch.bfloat16``): the dtype of the matmuls over all ``T·B`` steps
    at once, the input projection and the three gradient matmuls (half of the FLOPs; 5-10x
    faster in bfloat16 on CPUs with AMX). Their results are rounded back to float32 and the
    recurrent part (the per-step matmuls, the state) stays float32, as do the weights.
    ``low_recurrent``: the per-step matmuls in ``low`` too (the state cast each step, the
    product added to the float32 gates; ``benchmarks/lstm_precision.py`` measures it, no
    recipe uses it).
    """

    @staticmethod
    def forward(ctx, x, h0, c0, reset, w_ih, w_hh, b_ih, b_hh, low=None, low_recurrent=False):
        steps, batch, _ = x.shape
        hidden = w_hh.shape[1]
        # input projection of every step at once; the loop only adds the recurrent part
        x_flat = x.reshape(steps * batch, -1)
        if low is None:
            gates = torch.addmm(b_ih + b_hh, x_flat, w_ih.t())
        else:
            gates = torch.mm(x_flat.to(low), w_ih.t().to(low)).to(x.dtype).add_(b_ih + b_hh)
        gates = gates.view(steps, batch, 4 * hidden)
        w_hh_t = w_hh.t().contiguous()  # 20% faster per-step matmuls than the strided view
        step_low = low if low_recurrent else None
        if step_low is not None:
            w_hh_t = w_hh_t.to(step_low)
        ys = x.new_empty(steps, batch, hidden)
        cs = x.new_empty(steps, batch, hidden)
        tanh_c = x.new_empty(steps, batch, hidden)
        h_prev = x.new_empty(steps, batch, hidden)
        c_prev = x.new_empty(steps, batch, hidden)
        any_reset = reset.any(1).tolist()
        h, c = h0[0], c0[0]
        for t in range(steps):
            if t and any_reset[t]:
                r = reset[t].unsqueeze(-1)
                h, c = torch.where(r, h0[t], h), torch.where(r, c0[t], c)
            h_prev[t], c_prev[t] = h, c
            g = gates[t]
            if step_low is None:
                g.addmm_(h, w_hh_t)
            else:
                g.add_(torch.mm(h.to(step_low), w_hh_t))
            g[:, : 2 * hidden].sigmoid_()
            g[:, 2 * hidden: 3 * hidden].tanh_()
            g[:, 3 * hidden:].sigmoid_()
            i, f, cand, o = g.chunk(4, 1)
            c = torch.addcmul(f * c, i, cand, out=cs[t])
            torch.tanh(c, out=tanh_c[t])
            h = torch.mul(o, tanh_c[t], out=ys[t])
        ctx.save_for_backward(x, reset, w_ih, w_hh, gates, cs, tanh_c, h_prev, c_prev)
        ctx.low, ctx.step_low = low, step_low
        ctx.mark_non_differentiable(cs)
        return ys, cs

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_y, _grad_c):
        x, reset, w_ih, w_hh, gates, cs, tanh_c, h_prev, c_prev = ctx.saved_tensors
        steps, batch, hidden = cs.shape
        a = gates.view(steps, batch, 4, hidden)  # the activations i, f, g, o
        # the factors turning dc (dh for o) into the pre-activation gradients, in a few passes
        # over contiguous memory (elementwise ops on the strided gate views were 20% of the
        # update): s(1-s) for the sigmoids, 1-g² for the candidate, times each gate's partner
        # (g, c_prev, i, tanh_c)
        one = torch.ones((), dtype=cs.dtype)
        factors = torch.addcmul(a, a, a, value=-1)
        cand = a[:, :, 2]
        torch.addcmul(one, cand, cand, value=-1, out=factors[:, :, 2])
        factors.mul_(torch.stack([cand, c_prev, a[:, :, 0], tanh_c], 2))
        dc_from_dh = torch.addcmul(one, tanh_c, tanh_c, value=-1).mul_(a[:, :, 3])  # d c_t / d h_t
        f = a[:, :, 1]
        d_gates = torch.empty_like(factors)
        carried = reset.logical_not().unsqueeze(-1)  # state of step t came from step t-1
        any_reset = reset.any(1).tolist()
        if grad_y is None:
            grad_y = torch.zeros_like(cs)
        dh_next = torch.zeros_like(grad_y[0])
        dc_next = torch.zeros_like(grad_y[0])
        step_low = ctx.step_low
        w_hh_step = w_hh if step_low is None else w_hh.to(step_low)
        for t in range(steps - 1, -1, -1):
            dh = grad_y[t] + dh_next
            dc = torch.addcmul(dc_next, dh, dc_from_dh[t])
            # one contiguous multiply ([dc, dc, dc, dh] side by side; a broadcast was 4x slower)
            dg = torch.mul(factors[t].view(batch, 4 * hidden), torch.cat((dc, dc, dc, dh), 1),
                           out=d_gates[t].view(batch, 4 * hidden))
            dh_next = dg @ w_hh_step if step_low is None else (dg.to(step_low) @ w_hh_step).to(dg.dtype)
            dc_next = dc * f[t]
            if any_reset[t]:  # the state came from the batch, not from step t-1
                dh_next = dh_next * carried[t]
                dc_next = dc_next * carried[t]
        dg = d_gates.view(steps * batch, 4 * hidden)
        d_b = dg.sum(0)
        x_flat, h_flat = x.reshape(steps * batch, -1), h_prev.view(steps * batch, hidden)
        if ctx.low is not None:
            low = ctx.low
            dg, w_ih, x_flat, h_flat = dg.to(low), w_ih.to(low), x_flat.to(low), h_flat.to(low)
        dtype = x.dtype  # results back in the inputs' dtype
        d_x = (dg @ w_ih).to(dtype).view_as(x)
        d_w_ih = (dg.t() @ x_flat).to(dtype)
        d_w_hh = (dg.t() @ h_flat).to(dtype)
        return d_x, None, None, None, d_w_ih, d_w_hh, d_b, d_b, None, None


def reset_lstm(lstm: torch.nn.LSTM, x: torch.Tensor, h0: torch.Tensor, c0: torch.Tensor,
               reset: torch.Tensor, low: torch.dtype | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Batch-first wrapper: ``x [B, T, I]``, ``h0, c0 [B, T, H]``, ``reset bool[B, T]`` ->
    ``y, c [B, T, H]`` (``reset[:, 0]`` is forced on); ``low`` as :class:`ResetLSTMFunction`."""
    if low not in (None, torch.bfloat16):
        raise ValueError(f"low must be None or torch.bfloat16, got {low}")
    if lstm.num_layers != 1 or lstm.bidirectional or lstm.proj_size or not lstm.bias or not lstm.batch_first:
        raise ValueError("reset_lstm supports a batch-first, one-layer, unidirectional LSTM with biases")
    reset = reset.clone()
    reset[:, 0] = True
    tm = [v.transpose(0, 1).contiguous() for v in (x, h0, c0, reset)]
    y, c = ResetLSTMFunction.apply(*tm, lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0, low)
    return y.transpose(0, 1), c.transpose(0, 1)


class ResetLSTMModule(LSTMModule):
    """``LSTMModule`` whose recurrent mode runs :func:`reset_lstm` (same keys, same results).

    Unlike the parent, the hidden states it writes in recurrent mode are the true states
    after every step, not placeholders. :attr:`low` (``None`` or ``torch.bfloat16``, set by
    :func:`traced_rl.agents.maze.set_precision`) is the dtype of the recurrent mode's
    matmuls over all steps (see :class:`ResetLSTMFunction`); rollouts' single steps stay
    float32.
    """

    low: torch.dtype | None = None

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        lstm = self.lstm
        if not isinstance(lstm, torch.nn.LSTM) or lstm.num_layers != 1 or lstm.bidirectional or lstm.proj_size \
                or not lstm.bias or lstm.dropout:
            raise ValueError("ResetLSTMModule supports a one-layer, unidirectional nn.LSTM with biases, no dropout")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self.recurrent_mode:
            return self._step(tensordict)
        shape = tensordict.shape
        if len(shape) < 1:
            raise ValueError("ResetLSTMModule in recurrent mode needs a batch with a time dimension")
        td = tensordict.reshape(-1, shape[-1]) if len(shape) != 2 else tensordict
        in_key, h_key, c_key = self.in_keys[:3]
        x = td.get(in_key)
        h0, c0 = td.get(h_key, None), td.get(c_key, None)
        if h0 is None:
            h0 = x.new_zeros(*x.shape[:2], 1, self.lstm.hidden_size)
            c0 = torch.zeros_like(h0)
        is_init = td.get("is_init").reshape(x.shape[:2])
        y, c = reset_lstm(self.lstm, x, h0[..., 0, :], c0[..., 0, :], is_init, self.low)
        td.set(self.out_keys[0], y)
        td.set(self.out_keys[1], y.detach().unsqueeze(-2))
        td.set(self.out_keys[2], c.unsqueeze(-2))
        if td is not tensordict:
            tensordict.update(td.reshape(shape))
        return tensordict

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """One step for every batch element (rollouts); the parent's semantics, fewer ops."""
        in_key, h_key, c_key = self.in_keys[:3]
        x = tensordict.get(in_key)
        lead = x.shape[:-1]
        h, c = self.step(x.reshape(-1, x.shape[-1]), tensordict.get(h_key, None), tensordict.get(c_key, None),
                         tensordict.get("is_init", None))
        hidden = self.lstm.hidden_size
        tensordict.set(self.out_keys[0], h.reshape(*lead, hidden))
        tensordict.set(self.out_keys[1], h.reshape(*lead, 1, hidden))
        tensordict.set(self.out_keys[2], c.reshape(*lead, 1, hidden))
        return tensordict

    def step(self, x: torch.Tensor, h: torch.Tensor | None, c: torch.Tensor | None,
             is_init: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """``x [M, I]``, stored states ``h, c [M, 1, H]`` (or ``None``: zeros), ``is_init [M, 1]``
        -> new ``h, c [M, H]``; states are zeroed where ``is_init`` (a fresh episode)."""
        hidden = self.lstm.hidden_size
        if h is None:
            h = c = x.new_zeros(x.shape[0], hidden)
        else:
            h, c = h.reshape(-1, hidden), c.reshape(-1, hidden)
            if is_init is not None:
                keep = is_init.reshape(-1, 1).logical_not()
                h, c = h * keep, c * keep
        lstm = self.lstm
        gates = torch.addmm(lstm.bias_ih_l0 + lstm.bias_hh_l0, x, lstm.weight_ih_l0.t())
        if gates.requires_grad:
            gates = gates + h @ lstm.weight_hh_l0.t()
        else:
            gates.addmm_(h, lstm.weight_hh_l0.t())
        i, f, cand, o = gates.chunk(4, 1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(cand)
        return torch.sigmoid(o) * torch.tanh(c), c
