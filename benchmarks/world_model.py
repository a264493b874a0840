"""Throughput of the deform_wm world model at the paper's size on this machine.

Prints: a large matmul's GFLOP/s (fp32, bf16) as the ceiling, and whether this CPU computes bf16
natively (AMX / AVX512-BF16) or emulates it (then bf16 is timed over less and extrapolated); the train-step time at
batch 8 over 3 x 196 tokens, 6 layers x 384 (fp32 vs bf16 autocast); one CEM plan
(16 samples x 20 iterations, T = 3) fp32 vs bf16, all samples batched vs one sample per
forward (slow variants are timed over fewer iterations and extrapolated, marked "~"); and
several goals planned in one call; and the plan with the key/value cache against the full recompute,
in the same run; these last two in the default precision (bf16 where native, else fp32). Achieved GFLOP/s use analytic FLOP counts (2 x MACs).

    .venv/bin/python benchmarks/world_model.py            # full
    .venv/bin/python benchmarks/world_model.py --quick    # fewer repeats
    .venv/bin/python benchmarks/world_model.py --grad-steps-only --study-model  # the study's model's plan times
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from lerobot.configs.types import FeatureType, PolicyFeature  # noqa: E402

from deform_dataset.config import RenderConfig  # noqa: E402

from policies.deform_wm.configuration_deform_wm import DeformWMConfig  # noqa: E402
from policies.deform_wm.modeling_deform_wm import DeformWMPolicy  # noqa: E402
from policies.deform_wm.precision import native_bf16  # noqa: E402


def matmul_gflops(dtype: torch.dtype, n: int = 2048, reps: int = 5) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    t = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n**3 * reps / (time.perf_counter() - t) / 1e9


def dynamics_flops(cfg: DeformWMConfig, frames: int, key_frames: int | None = None) -> float:
    """FLOPs of one dynamics forward computing `frames` frames' tokens that attend `key_frames`
    frames (default: the same frames; SDPA computes the full L x L). A cached step is frames=1."""
    n_tok, n_key, d = frames * cfg.n_patches, (key_frames or frames) * cfg.n_patches, cfg.width
    per_token_layer = 4 * d * d + 2 * d * cfg.mlp_dim + 2 * n_key * d  # qkv+proj, MLP, QK^T + AV
    macs = n_tok * (cfg.depth * per_token_layer + 2 * d * cfg.latent_dim)
    return 2.0 * macs


def make_policy(**kw) -> DeformWMPolicy:
    kw.setdefault("camera_view_size", RenderConfig().view_size)  # what deform-export's meta would give
    kw = MODEL | kw
    cfg = DeformWMConfig(device="cpu", cem_prior=False, input_features={"observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, 224, 224))},
                         output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))}, **kw)
    return DeformWMPolicy(cfg)


def train_step_time(bf16: bool | None, reps: int) -> float:
    policy = make_policy(train_bf16=bf16)
    policy.train()
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)
    h = policy.config.n_history
    batch = {"observation.images.top": torch.rand(8, h + 1, 3, 224, 224),
             "observation.images.top_is_pad": torch.zeros(8, h + 1, dtype=torch.bool),
             "action": torch.rand(8, h, 4) * 0.1, "action_is_pad": torch.zeros(8, h, dtype=torch.bool)}
    times = []
    for _ in range(reps + 1):
        t = time.perf_counter()
        loss, _ = policy.forward(batch)
        loss.backward()
        opt.step()
        opt.zero_grad()
        times.append(time.perf_counter() - t)
    return min(times[1:])


def plan_time(bf16: bool | None, micro: int, iterations: int, goals: int = 1, kv_cache: bool = False,
              grad_steps: int = 0, grad_starts: int = 1, replan_after: int = 0, **overrides) -> tuple[float, float]:
    """The fastest of REPEATS plans; ``replan_after`` = k > 0: MPC's replan of the 3 - k grips left
    after k executed ones, from the k frames and grips before the current one (deform-eval --mpc_history)."""
    policy = make_policy(plan_bf16=bf16, plan_microbatch=micro, cem_iterations=iterations, horizon=3, seed=0,
                         plan_kv_cache=kv_cache, cem_grad_steps=grad_steps, cem_grad_starts=grad_starts, **overrides)
    cur, goal = torch.rand(goals, 3, 224, 224), torch.rand(goals, 3, 224, 224)
    hist = {}
    if replan_after:
        hist = {"history_images": torch.rand(goals, replan_after, 3, 224, 224),
                "history_actions": policy.unnormalize_actions(torch.zeros(goals, replan_after, 4))}
    horizon = 3 - replan_after
    policy.config.cem_iterations, policy.config.cem_grad_steps = 1, min(grad_steps, 1)
    policy.plan(cur[:1], goal[:1])  # warm-up (one-time allocations)
    policy.config.cem_iterations, policy.config.cem_grad_steps = iterations, grad_steps
    best = float("inf")
    for _ in range(REPEATS):  # min over repeats: the box is shared, contention only adds time
        t = time.perf_counter()
        policy.plan(cur, goal, horizon, **hist)
        best = min(best, time.perf_counter() - t)
    return best, iterations


REPEATS = 1
MODEL: dict = {}  # config overrides of the model timed (--study-model); empty: the paper's size
# scripts/planning_quality.sh's px196 model (depth 3, width 192, 196 px): the planning study's plan times
STUDY_MODEL = dict(depth=3, width=192, n_heads=3, mlp_dim=768, encoder_input_size=196)


def main():
    global REPEATS, MODEL
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--repeats", type=int, default=2, help="timed repeats per CEM variant (min is printed)")
    ap.add_argument("--kv-cache-only", action="store_true", help="only the ceiling and the key/value cache comparison")
    ap.add_argument("--grad-steps-only", action="store_true",
                    help="only the ceiling and CEM + gradient steps (cem_grad_steps) against CEM with more iterations")
    ap.add_argument("--study-model", action="store_true",
                    help="time the planning study's model (scripts/planning_quality.sh: depth 3, width 192, 196 px)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    MODEL = STUDY_MODEL if args.study_model else {}
    cfg = DeformWMConfig(device="cpu", cem_prior=False, **MODEL)
    reps = 1 if args.quick else 3
    REPEATS = 1 if args.quick else args.repeats
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; model: {cfg.n_history} x {cfg.n_patches} tokens, "
          f"{cfg.depth} layers x {cfg.width}, {cfg.n_heads} heads, MLP {cfg.mlp_dim}")
    native, unit = native_bf16("cpu")
    f32, bf = matmul_gflops(torch.float32), matmul_gflops(torch.bfloat16, reps=5 if native else 1)
    print(f"matmul 2048^3: fp32 {f32:.0f} GFLOP/s, bf16 {bf:.1f} GFLOP/s; load average {os.getloadavg()[0]:.1f}", flush=True)
    # Emulated bf16 (no AMX / AVX512-BF16) is 12-17x slower than fp32: timed once, over 1 CEM iteration.
    auto = "bf16" if native else "fp32"
    print(f"bf16 {'native' if native else 'emulated'}: {unit}; the default (plan_bf16 / train_bf16 unset) "
          f"computes in {auto}", flush=True)

    T, S, iters = 3, cfg.cem_samples, cfg.cem_iterations
    plan_flops = S * iters * sum(dynamics_flops(cfg, min(k + 1, cfg.n_history)) for k in range(T))
    if args.kv_cache_only:
        return kv_cache_comparison(cfg, plan_flops, auto)
    if args.grad_steps_only:
        return grad_steps_comparison(cfg, auto, goals=2 if args.quick else 4)
    fwd = dynamics_flops(cfg, cfg.n_history)
    step_flops = 3 * fwd * 8  # forward + backward ~ 3x forward, batch 8 (encoder is negligible)
    for bf16 in (False, True):
        t = train_step_time(bf16, reps if native or not bf16 else 1)
        print(f"train step, batch 8, {'bf16' if bf16 else 'fp32'}{'' if native or not bf16 else ' (emulated)'}: "
              f"{t:.2f} s  ({step_flops / t / 1e9:.0f} GFLOP/s)"
              f"  -> 10 epochs x 25 steps (50 episodes x 4 frames): {250 * t / 60:.1f} min compute", flush=True)

    # A plan from one frame: rollout step k sees k+1 real frames (padding is skipped).
    print(f"CEM plan {S} x {iters}, T={T}: {plan_flops / 1e12:.2f} TFLOP")
    for bf16 in (True, False):
        for micro, label in ((64, "batched"), (1, "one sample at a time")):
            if bf16 and not native and micro == 1:
                print(f"  bf16 {label:22s}: skipped (emulated)", flush=True)
                continue
            fast = bf16 == native  # the precision this CPU computes fastest
            if fast and micro != 1:
                it = iters
            elif (bf16 and not native) or (micro == 1 and not fast):  # emulated, or the slowest pair
                it = 1
            else:
                it = 2 if args.quick else 4
            t, ran = plan_time(bf16, micro, it)
            full = t * iters / ran
            mark = "~" if ran != iters else " "
            print(f"  {'bf16' if bf16 else 'fp32'} {label:22s}: {mark}{full:6.1f} s per plan "
                  f"({plan_flops / full / 1e9:.0f} GFLOP/s){'' if ran == iters else f'  [timed {ran} iterations]'}",
                  flush=True)
    goals, it = 4, 2 if args.quick else 5
    for micro in (16, 32, 64):
        t, ran = plan_time(None, micro, it, goals=goals)
        full = t * iters / ran
        print(f"  {auto}, {goals} goals in one call, micro-batch {micro:2d}: ~{full:6.1f} s ({full / goals:.1f} s per goal, "
              f"{goals * plan_flops / full / 1e9:.0f} GFLOP/s)  [timed {ran} iterations]", flush=True)

    kv_cache_comparison(cfg, plan_flops, auto)
    grad_steps_comparison(cfg, auto, goals=2 if args.quick else 4)


def grad_steps_comparison(cfg: DeformWMConfig, precision: str, goals: int) -> None:
    """What the gradient steps after CEM (cem_grad_steps; from cem_elites starts too) cost against doubling
    CEM's iterations, in this same run: several goals in one call, the key/value cache on (the planner's defaults)."""
    iters = cfg.cem_iterations
    base, _ = plan_time(None, cfg.plan_microbatch, iters, goals=goals, kv_cache=True)
    for steps in (10, 20):
        t, _ = plan_time(None, cfg.plan_microbatch, iters, goals=goals, kv_cache=True, grad_steps=steps)
        print(f"  {precision}, {goals} goals: CEM {cfg.cem_samples} x {iters} {base:5.1f} s, + {steps} gradient steps "
              f"{t:5.1f} s -> {t / base:.2f}x the time", flush=True)
    starts = cfg.cem_elites
    t, _ = plan_time(None, cfg.plan_microbatch, iters, goals=goals, kv_cache=True, grad_steps=20, grad_starts=starts)
    print(f"  {precision}, {goals} goals: + 20 gradient steps from {starts} starts (cem_grad_starts) {t:5.1f} s -> "
          f"{t / base:.2f}x", flush=True)
    draws = 4
    t, _ = plan_time(None, cfg.plan_microbatch, iters, goals=goals, kv_cache=True, grad_steps=20, cem_grad_noise=0.03,
                     cem_grad_draws=draws)
    print(f"  {precision}, {goals} goals: + 20 robust gradient steps over {draws} perturbations (cem_grad_noise) "
          f"{t:5.1f} s -> {t / base:.2f}x", flush=True)
    double, _ = plan_time(None, cfg.plan_microbatch, 2 * iters, goals=goals, kv_cache=True)
    print(f"  {precision}, {goals} goals: CEM {cfg.cem_samples} x {2 * iters} {double:5.1f} s -> {double / base:.2f}x",
          flush=True)


def kv_cache_comparison(cfg: DeformWMConfig, plan_flops: float, precision: str) -> None:
    """The key/value cache: each rollout step computes only the new frame's tokens (attending the
    cached frames), against the full recompute, in this same run, in the default precision."""
    T, S, iters = 3, cfg.cem_samples, cfg.cem_iterations
    cached_flops = S * iters * sum(dynamics_flops(cfg, 1, key_frames=k + 1) for k in range(T))
    print(f"CEM plan with the key/value cache: {cached_flops / 1e12:.2f} TFLOP ({cached_flops / plan_flops:.2f}x)")
    for micro in (16, 64):
        base, _ = plan_time(None, micro, iters)
        cached, _ = plan_time(None, micro, iters, kv_cache=True)
        print(f"  {precision}, micro-batch {micro:2d}: full recompute {base:5.1f} s, cached {cached:5.1f} s per plan "
              f"-> {cached / base:.2f}x the time (target <= 0.40x)", flush=True)
    # MPC's replans from the history (--mpc_history): its frames' keys and values once per goal (history_kv)
    for k in (1, 2):
        full = S * iters * sum(dynamics_flops(cfg, k + j + 1) for j in range(T - k))
        cached_flops = S * iters * sum(dynamics_flops(cfg, 1, key_frames=k + j + 1) for j in range(T - k))
        base, _ = plan_time(None, 64, iters, replan_after=k)
        cached, _ = plan_time(None, 64, iters, kv_cache=True, replan_after=k)
        print(f"  {precision}, MPC's replan of {T - k} grip(s) from {k + 1} frames: full recompute {base:5.1f} s, "
              f"cached {cached:5.1f} s -> {cached / base:.2f}x the time (FLOP ratio {cached_flops / full:.2f}x)", flush=True)


if __name__ == "__main__":
    main()
