"""The student's LSTM in float32 against bfloat16 on this CPU: what ``precision=bf16`` buys
today and what the recurrent steps (float32 in every precision) would add (issue 41, point 5).

Times, on the maze student's shapes (``T=256`` steps, ``B=16`` envs, input 149, hidden 256):

- the matmul over all ``T·B`` rows (``[4096, 149] x [149, 1024]``), float32 and bfloat16;
- one recurrent step's matmul forward (``[16, 256] x [256, 1024]``) and backward
  (``[16, 1024] x [1024, 256]``), float32 and bfloat16 (the state cast to bfloat16 each step,
  the weight once per pass, the result added to a float32 buffer: what a bfloat16 recurrent
  step would cost inside ``ResetLSTMFunction``);
- a whole ``ResetLSTMFunction`` pass, forward + BPTT, with ``low=None`` (``precision=fp32``),
  ``low=torch.bfloat16`` (``precision=bf16``) and ``low_recurrent=True`` on top (the per-step
  matmuls in bfloat16 too; no recipe uses it).

The last line gives the saving per PPO update of bfloat16 recurrent steps, measured on the
whole pass and projected from the step matmuls alone: (float32 step − bfloat16 step) x 256
steps x (forward + backward) x the update's passes. bfloat16 is only
fast where the CPU has AVX-512 BF16 or AMX (``traced_rl.precision.bf16_supported``).

    python benchmarks/lstm_precision.py [--repeats 200] [--passes 5] [--threads 1]
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Callable

import torch

from traced_rl.agents.lstm import ResetLSTMFunction
from traced_rl.precision import bf16_supported

T, B, IN, H = 256, 16, 149, 256


def best_of(fn: Callable[[], object], repeats: int, rounds: int = 5) -> float:
    """The fastest of ``rounds`` means over ``repeats`` calls, in seconds per call."""
    fn()
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        best = min(best, (time.perf_counter() - start) / repeats)
    return best


def step_matmuls(repeats: int) -> dict[str, tuple[float, float]]:
    """``name -> (float32 s, bfloat16 s)`` per call for the big and the per-step matmuls."""
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(T * B, IN, generator=gen)
    w_ih = torch.randn(4 * H, IN, generator=gen)
    h = torch.randn(B, H, generator=gen)
    w_hh_t = torch.randn(H, 4 * H, generator=gen)
    dg = torch.randn(B, 4 * H, generator=gen)
    w_hh = torch.randn(4 * H, H, generator=gen)
    acc = torch.zeros(B, 4 * H)
    acc_h = torch.zeros(B, H)
    w_ih_lo, w_hh_t_lo, w_hh_lo = (w.to(torch.bfloat16) for w in (w_ih, w_hh_t, w_hh))
    return {
        f"all-steps matmul [{T * B}, {IN}] x [{IN}, {4 * H}]": (
            best_of(lambda: torch.mm(x, w_ih.t()), max(repeats // 20, 5)),
            best_of(lambda: torch.mm(x.to(torch.bfloat16), w_ih_lo.t()).float(), max(repeats // 20, 5))),
        f"recurrent step, forward [{B}, {H}] x [{H}, {4 * H}]": (
            best_of(lambda: acc.addmm_(h, w_hh_t), repeats),
            best_of(lambda: acc.add_(torch.mm(h.to(torch.bfloat16), w_hh_t_lo)), repeats)),
        f"recurrent step, backward [{B}, {4 * H}] x [{4 * H}, {H}]": (
            best_of(lambda: torch.mm(dg, w_hh, out=acc_h), repeats),
            best_of(lambda: acc_h.copy_(torch.mm(dg.to(torch.bfloat16), w_hh_lo)), repeats)),
    }


def lstm_pass(low: torch.dtype | None, repeats: int, low_recurrent: bool = False) -> float:
    """Seconds for one ``ResetLSTMFunction`` forward + backward on the maze shapes."""
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(T, B, IN, generator=gen, requires_grad=True)
    h0, c0 = torch.zeros(T, B, H), torch.zeros(T, B, H)
    reset = torch.rand(T, B, generator=gen) < 1 / 160  # ~ one episode end per 160 steps, as late in training
    reset[0] = True
    weights = [torch.randn(s, generator=gen).mul_(0.05).requires_grad_() for s in ((4 * H, IN), (4 * H, H), (4 * H,), (4 * H,))]

    def once() -> None:
        y, _ = ResetLSTMFunction.apply(x, h0, c0, reset, *weights, low, low_recurrent)
        y.sum().backward()

    return best_of(once, repeats, rounds=3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=200, help="calls per timing round of a per-step matmul")
    parser.add_argument("--passes", type=int, default=5, help="LSTM forward + backward passes per PPO update")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    native = bf16_supported("cpu")
    print(f"machine: {platform.machine()} {platform.processor() or ''}, {torch.get_num_threads()} thread(s), "
          f"torch {torch.__version__}; native bfloat16 (AVX-512 BF16 / AMX): {native}")
    if not native:
        print("bfloat16 is emulated here (slower than float32): the bfloat16 columns say nothing about "
              "CPUs with native support")
    print("| operation | float32 | bfloat16 | speed-up |")
    print("|---|---:|---:|---:|")
    steps = step_matmuls(args.repeats)
    for name, (f32, b16) in steps.items():
        print(f"| {name} | {f32 * 1e6:,.1f} µs | {b16 * 1e6:,.1f} µs | {f32 / b16:.2f}x |")
    f32, b16, b16_steps = lstm_pass(None, 3), lstm_pass(torch.bfloat16, 3), lstm_pass(torch.bfloat16, 3, True)
    print(f"| ResetLSTMFunction forward + BPTT, T={T} B={B}: precision=fp32 / precision=bf16 | {f32 * 1e3:,.1f} ms "
          f"| {b16 * 1e3:,.1f} ms | {f32 / b16:.2f}x |")
    print(f"| the same, precision=fp32 / bf16 with bfloat16 recurrent steps (low_recurrent) | {f32 * 1e3:,.1f} ms "
          f"| {b16_steps * 1e3:,.1f} ms | {f32 / b16_steps:.2f}x |")
    fwd, bwd = (steps[k] for k in list(steps)[1:])
    projected = ((fwd[0] - fwd[1]) + (bwd[0] - bwd[1])) * T * args.passes
    print(f"\nbfloat16 recurrent steps on top of precision=bf16, per PPO update ({args.passes} passes): "
          f"{(b16 - b16_steps) * args.passes * 1e3:,.1f} ms saved measured on the whole pass, "
          f"{projected * 1e3:,.1f} ms projected from the step matmuls alone ({T} steps x forward + backward)")


if __name__ == "__main__":
    main()
