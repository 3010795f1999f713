"""Planner speed at the keypoint paper's MPPI setting, against pytorch-mppi and the matmul roofline.

Run:  .venv/bin/python benchmarks/speed/planner_speed.py  [--rounds 15] [--out results/planner_speed.json]
      [--quick: 3 rounds of 2 plans, 2 episodes, to check it runs]
      VISMPC_CPU_ISA=avx2 ...: the paths of an AVX2-only CPU (no fused oneDNN linears, oneDNN capped
      at AVX2; see vismpc.device), on any CPU

Setting (Keypoints into the Future, appendix §7.2 and §8): MPPI with N=1000 samples, M=3
iterations, horizon H=10, β=0.7; dynamics an MLP with two hidden layers of 500 units over an
18-dimensional keypoint-and-pusher state with one step of history (input z_{t-1:t} = 36 plus a
2-D action = 38), predicting the change of z; random weights; the latent L2 cost Σ_t ||z_t - z*||.

Measured in one process, one after the other, in `rounds` alternating rounds, each the mean of
`reps` plans; the figure is the best round (the roofline also takes the best matmul time), the
median and worst rounds are kept too, because other processes share this machine's 2 cores:
  vismpc_fp32_ms, vismpc_cem_fp32_ms  vismpc MPPI / CEM (1000 samples, 50 elites, 3 iterations), fp32
  vismpc_bf16_ms                      vismpc MPPI with the rollout in bfloat16 (costs in fp32)
  pytorch_mppi_ms                     pytorch_mppi.MPPI on the same dynamics, cost, N, H, 3 iterations
  roofline_fp32_ms, roofline_bf16_ms  H*M * Σ_layers (best time of that layer's matmul, over several
                                      probes: torch.mm in both weight layouts, F.linear, and the very
                                      op the planner runs), measured in the same rounds, precision and
                                      threads as the planners: a lower bound on the plan's time, so
                                      *_roofline_fraction (roofline / planner) is <= 1
  bf16_plan_agreement                 relative fp32 cost difference of the bf16 and fp32 plans (same seeds)
  pusher_success_{fp32,bf16}          closed-loop success on the analytic pusher task, both precisions
plus a profile of one fp32 and one bf16 plan, and the same timings on CUDA when a GPU is present.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F

from vismpc.actions import ActionSpec
from vismpc.control import MPCController, run_episode
from vismpc.costs import latent_l2
from vismpc.device import cpu_isa_limited, cpu_op_works
from vismpc.methods.analytic import PusherDiscCost, PusherDiscEnv, PusherDiscModel, precision_dtype
from vismpc.planning import CEMConfig, CEMPlanner, MPPIConfig, MPPIPlanner

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: provenance.py
from provenance import stamp  # noqa: E402

S, A, HID, HIST = 18, 2, 500, 1  # state dim, action dim, hidden units, steps of history
N, M, H = 1000, 3, 10
SPEC = ActionSpec.box([-1.0] * A, [1.0] * A)


@dataclass
class LatentPrediction:
    latents: torch.Tensor  # [B,H,S]


def _fused_ok(device: torch.device, dtype: torch.dtype, op, reference, *shapes) -> bool:
    """Whether the fused oneDNN `op` runs on this CPU for `dtype` at the planner's `shapes` (oneDNN
    has no bf16 inner product below AVX-512, for one) and agrees with `reference`."""
    if device.type != "cpu" or op is None or not torch.backends.mkldnn.is_available():
        return False
    g = torch.Generator().manual_seed(0)
    args = [torch.randn(shape, generator=g).to(dtype) for shape in shapes]
    if not cpu_op_works(op, *args):
        return False
    tol = 1e-4 if dtype == torch.float32 else 5e-2
    return torch.allclose(op(*args).float(), reference(*args).float(), atol=tol, rtol=tol)


def _linear_relu_fn(device: torch.device, dtype: torch.dtype) -> tuple:
    """`(x [B,K], w [N,K], b [N]) -> relu(x w^T + b)` and its name: on CPU oneDNN's fused
    linear+bias+ReLU (`torch.ops.mkldnn._linear_pointwise`, what inductor emits; AMX or AVX512-BF16
    for bfloat16) where it runs for `dtype`, else addmm and an in-place ReLU."""
    base = getattr(torch.ops.mkldnn, "_linear_pointwise", None) if device.type == "cpu" else None
    fused = None if base is None else (lambda x, w, b: base(x, w, b, "relu", [], ""))
    reference = lambda x, w, b: torch.relu(x @ w.T + b)  # noqa: E731
    if all(_fused_ok(device, dtype, fused, reference, (N, k), (HID, k), (HID,)) for k in ((HIST + 1) * S + A, HID)):
        return fused, "onednn_linear_relu"
    return (lambda x, w, b: torch.addmm(b, x, w.T).relu_()), "addmm_relu"


def _linear_add_fn(device: torch.device, dtype: torch.dtype) -> tuple:
    """`(x [B,K], other [B,N], w [N,K], b [N]) -> x w^T + b + other` and its name: on CPU oneDNN's
    linear with a fused sum post-op (`torch.ops.mkldnn._linear_pointwise.binary`) where it runs for
    `dtype`, else addmm and add_."""
    base = getattr(torch.ops.mkldnn, "_linear_pointwise", None) if device.type == "cpu" else None
    fused = None if base is None else (lambda x, o, w, b: base.binary(x, o, w, b, "add"))
    if _fused_ok(device, dtype, fused, lambda x, o, w, b: x @ w.T + b + o, (N, HID), (N, S), (S, HID), (S,)):
        return fused, "onednn_linear_add"
    return (lambda x, o, w, b: torch.addmm(o, x, w.T).add_(b)), "addmm_add"


class KeypointMLP:
    """z_{t+1} = z_t + MLP([z_{t-1}, z_t, a_t]); WorldModel with state `[(HIST+1)*S]`.

    `rollout` is the fast path: per-step inputs in one preallocated `[H,B,38]` buffer (actions
    written once), the two hidden layers as fused linear+bias+ReLU calls, the output layer as a
    linear with a fused residual add of z_t; `precision='bf16'` casts the weights once and runs the whole rollout in
    bfloat16. `step` is the plain per-step function handed to pytorch-mppi."""

    def __init__(self, generator: torch.Generator, device="cpu", precision: str = "fp32") -> None:
        d_in = (HIST + 1) * S + A

        def init(fan_in, shape, scale=1.0):
            bound = scale / fan_in**0.5
            return ((torch.rand(shape, generator=generator) * 2 - 1) * bound).to(device)

        self.w1, self.b1 = init(d_in, (d_in, HID)), init(d_in, (HID,))
        self.w2, self.b2 = init(HID, (HID, HID)), init(HID, (HID,))
        self.w3, self.b3 = init(HID, (HID, S), 0.1), init(HID, (S,), 0.1)
        self.device = torch.device(device)
        self.set_precision(precision)

    def set_precision(self, precision: str) -> None:
        """Casts the weights once for rollouts in 'fp32' or 'bf16' and picks the linear ops that run
        on this CPU in that precision."""
        self.precision, dt = precision, precision_dtype(precision)
        (self.linear_relu, relu_name), (self.linear_add, add_name) = (
            _linear_relu_fn(self.device, dt), _linear_add_fn(self.device, dt))
        self.linear_path = f"{relu_name}+{add_name}"
        self.cast = [self.w1.T.to(dt).contiguous(), self.b1.to(dt), self.w2.T.to(dt).contiguous(),
                     self.b2.to(dt), self.w3.T.to(dt).contiguous(), self.b3.to(dt)]

    def observe(self, obs):
        return torch.as_tensor(obs[-1], dtype=torch.float32, device=self.device)

    def step(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Plain fp32 step `[K,36] x [K,2] -> [K,36]`."""
        x = torch.cat([state, action], -1)
        h = torch.relu(x @ self.w1 + self.b1)
        h = torch.relu(h @ self.w2 + self.b2)
        z = state[:, -S:] + h @ self.w3 + self.b3
        return torch.cat([state[:, S:], z], -1)

    def rollout(self, state: torch.Tensor, actions: torch.Tensor) -> LatentPrediction:
        """Latents `[B,H,S]` after each of `actions [B,H,A]` from `state [(HIST+1)*S]`."""
        w1, b1, w2, b2, w3, b3 = self.cast
        dt = w2.dtype
        b, h, _ = actions.shape
        zs = (HIST + 1) * S
        x = torch.empty(h, b, zs + A, device=actions.device, dtype=dt)  # step t: [z_{t-1}, z_t, a_t]
        x[:, :, zs:] = actions.transpose(0, 1)
        x[0, :, :zs] = state.to(dt)
        lat = torch.empty(h, b, S, device=actions.device, dtype=dt)
        for t in range(h):
            h2 = self.linear_relu(self.linear_relu(x[t], w1, b1), w2, b2)
            lat[t] = self.linear_add(h2, x[t, :, zs - S : zs], w3, b3)
            if t + 1 < h:
                x[t + 1, :, : zs - S] = x[t, :, S:zs]
                x[t + 1, :, zs - S : zs] = lat[t]
        return LatentPrediction(lat.transpose(0, 1))


def flops_per_plan() -> int:
    d_in = (HIST + 1) * S + A
    return 2 * N * H * M * (d_in * HID + HID * HID + HID * S)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def mean_ms(fn, device, reps: int) -> float:
    sync(device)
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    sync(device)
    return (time.perf_counter() - t) / reps * 1e3


def roofline_probes(model: KeypointMLP) -> dict[str, dict]:
    """Per layer of `model` (in its precision): the ways to compute that layer's matmul on a
    [N,K] input whose best time bounds the planner's from below: torch.mm with the weight [K,N]
    and (the planner's layout) [N,K] transposed, F.linear, and the planner's own op."""
    g = torch.Generator().manual_seed(0)
    w1, b1, w2, b2, w3, b3 = model.cast
    dt, dev = w1.dtype, w1.device
    probes = {}
    for w, b, last in ((w1, b1, False), (w2, b2, False), (w3, b3, True)):
        n, k = w.shape
        x = torch.randn(N, k, generator=g).to(dev, dt)
        o = torch.randn(N, n, generator=g).to(dev, dt)
        wk = w.T.contiguous()
        own = ((lambda x=x, o=o, w=w, b=b: model.linear_add(x, o, w, b)) if last
               else (lambda x=x, w=w, b=b: model.linear_relu(x, w, b)))
        probes[f"{N}x{k}x{n}"] = {"flops": 2 * N * k * n, "mm": lambda x=x, wk=wk: torch.mm(x, wk),
                                  "mm_transposed": lambda x=x, w=w: torch.mm(x, w.T),
                                  "linear": lambda x=x, w=w, b=b: F.linear(x, w, b), "planner_op": own}
    return probes


def roofline(probes: dict, samples: dict) -> tuple[float, dict]:
    """H*M * Σ_layers (best time over probes and rounds) in ms, and per layer its GFLOP/s and the
    probe that gave it."""
    total, per = 0.0, {}
    for layer, ops in probes.items():
        name, best = min(((op, min(samples[(layer, op)])) for op in ops if op != "flops"), key=lambda t: t[1])
        per[layer] = {"gflops": round(ops["flops"] / best / 1e6, 1), "best_probe": name}
        total += best
    return round(total * H * M, 3), per


def problem(device, precision="fp32", seed=0):
    g = torch.Generator().manual_seed(seed)
    model = KeypointMLP(g, device, precision)
    state = (torch.randn((HIST + 1) * S, generator=g)).to(device)
    goal = (torch.randn(S, generator=g)).to(device)
    objective = lambda actions: latent_l2(model.rollout(state, actions).latents, goal)
    return model, state, goal, objective


def vismpc_planner(kind: str, device, seed=0):
    if kind == "cem":
        return CEMPlanner(SPEC, CEMConfig(horizon=H, population=N, elites=50, iterations=M), device, seed=seed)
    return MPPIPlanner(SPEC, MPPIConfig(samples=N, iterations=M, horizon=H), device, seed=seed)


def pytorch_mppi_plan_fn(model: KeypointMLP, state, goal, device):
    """pytorch_mppi.MPPI on the same dynamics and cost; one plan = reset + M calls of command()
    without shifting (its documented way to refine the same nominal trajectory)."""
    from pytorch_mppi import MPPI

    cfg = MPPIConfig()
    sigma = cfg.noise_std * 1.0  # half-range of [-1,1] is 1
    ctrl = MPPI(
        lambda s, u: model.step(s, u),
        lambda s, u: torch.linalg.vector_norm(s[:, -S:] - goal, dim=-1),
        nx=(HIST + 1) * S,
        noise_sigma=torch.eye(A, device=device) * sigma**2,
        num_samples=N,
        horizon=H,
        device=device,
        lambda_=1.0 / cfg.temperature,
        u_min=-torch.ones(A, device=device),
        u_max=torch.ones(A, device=device),
    )

    def plan():
        ctrl.reset()
        for _ in range(M):
            ctrl.command(state, shift_nominal_trajectory=False)
        return ctrl.U

    return plan


def time_contenders(device, rounds: int, reps: int) -> dict:
    """Best (and median) over alternating rounds of the mean ms per plan of each contender; in the
    same rounds the roofline probes (`roofline_probes`) of both precisions, 10*reps calls each."""
    torch.manual_seed(0)  # pytorch_mppi draws from the global generator
    model, state, goal, obj32 = problem(device, "fp32")
    model16, _, _, obj16 = problem(device, "bf16")
    mppi, cem = vismpc_planner("mppi", device), vismpc_planner("cem", device)
    theirs = pytorch_mppi_plan_fn(model, state, goal, device)
    contenders = {
        "vismpc_fp32_ms": lambda: mppi.plan(obj32),
        "vismpc_bf16_ms": lambda: mppi.plan(obj16),
        "vismpc_cem_fp32_ms": lambda: cem.plan(obj32),
        "pytorch_mppi_ms": theirs,
    }
    probes = {"fp32": roofline_probes(model), "bf16": roofline_probes(model16)}
    calls = {(p, layer, op): fn for p, layers in probes.items() for layer, ops in layers.items()
             for op, fn in ops.items() if op != "flops"}
    with torch.inference_mode():
        for fn in [*contenders.values(), *calls.values()]:
            for _ in range(3):
                fn()
        samples = {k: [] for k in [*contenders, *calls]}
        for _ in range(rounds):
            for k, fn in contenders.items():
                samples[k].append(mean_ms(fn, device, reps))
            for k, fn in calls.items():
                samples[k].append(mean_ms(fn, device, 10 * reps))
    out = {k: round(min(samples[k]), 3) for k in contenders}
    out["median_ms"] = {k: round(statistics.median(samples[k]), 3) for k in contenders}
    out["max_ms"] = {k: round(max(samples[k]), 3) for k in contenders}
    for p, layers in probes.items():
        out[f"roofline_{p}_ms"], out[f"matmul_{p}"] = roofline(
            layers, {(layer, op): samples[(p, layer, op)] for layer, ops in layers.items() for op in ops if op != "flops"})
    out["linear_path"] = {"fp32": model.linear_path, "bf16": model16.linear_path}
    return out


def plan_agreement(device, seeds=range(5)) -> dict:
    """Relative difference of the fp32 costs of the bf16 and fp32 plans from the same seed."""
    diffs = []
    for s in seeds:
        _, _, _, obj32 = problem(device, "fp32", seed=s)
        _, _, _, obj16 = problem(device, "bf16", seed=s)
        with torch.inference_mode():
            p32 = vismpc_planner("mppi", device, seed=s).plan(obj32)
            p16 = vismpc_planner("mppi", device, seed=s).plan(obj16)
            c32, c16 = obj32(p32[None]).item(), obj32(p16[None]).item()
        diffs.append(abs(c16 - c32) / abs(c32))
    return {"bf16_plan_agreement": round(max(diffs), 5), "bf16_plan_agreement_mean": round(sum(diffs) / len(diffs), 5)}


def pusher_success(precision: str, episodes: int = 10) -> float:
    """Closed-loop success rate on the analytic pusher task with the paper's MPPI setting."""
    wins = 0
    for seed in range(episodes):
        env = PusherDiscEnv()
        env.reset(seed=seed)
        model = PusherDiscModel(precision=precision)
        planner = MPPIPlanner(model.spec, MPPIConfig(), seed=seed)
        controller = MPCController(model, PusherDiscCost(), planner)
        wins += run_episode(env, controller, env.goal, steps=100, seed=seed).success
    return wins / episodes


def profile(device, precision: str, top: int = 8) -> list[dict]:
    """Top ops by self time for a few plans."""
    _, _, _, obj = problem(device, precision)
    planner = vismpc_planner("mppi", device)
    with torch.inference_mode():
        planner.plan(obj)
        with torch.profiler.profile() as prof:
            for _ in range(3):
                planner.plan(obj)
    events = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    total = sum(e.self_cpu_time_total for e in events)
    return [{"op": e.key, "self_pct": round(100 * e.self_cpu_time_total / total, 1), "calls_per_plan": e.count // 3}
            for e in events[:top]]


def run_device(device: torch.device, rounds: int, reps: int) -> dict:
    out = time_contenders(device, rounds, reps)
    fastest = min(out["vismpc_fp32_ms"], out["vismpc_bf16_ms"])
    out["speedup_vs_pytorch_mppi"] = round(out["pytorch_mppi_ms"] / fastest, 3)
    out["speedup_vs_pytorch_mppi_fp32_only"] = round(out["pytorch_mppi_ms"] / out["vismpc_fp32_ms"], 3)
    out["fp32_roofline_fraction"] = round(out["roofline_fp32_ms"] / out["vismpc_fp32_ms"], 3)
    out["bf16_roofline_fraction"] = round(out["roofline_bf16_ms"] / out["vismpc_bf16_ms"], 3)
    for p in ("fp32", "bf16"):
        if out[f"{p}_roofline_fraction"] > 1:  # the probes missed the peak: say so, never hide it
            print(f"planner_speed: warning: {p} roofline fraction {out[f'{p}_roofline_fraction']} > 1 on {device}",
                  file=sys.stderr)
    out.update(plan_agreement(device))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--out", default="results/planner_speed.json")
    parser.add_argument("--skip-cpu", action="store_true", help="only the CUDA figures (for a GPU machine)")
    parser.add_argument("--quick", action="store_true", help="3 rounds of 2 plans and 2 episodes: checks it runs")
    args = parser.parse_args()
    if args.quick:
        args.rounds, args.reps, args.episodes = 3, 2, 2

    result: dict = {
        "setting": {"samples": N, "iterations": M, "horizon": H, "beta": 0.7, "state_dim": S, "history": HIST,
                    "action_dim": A, "hidden": [HID, HID], "mlp_input": (HIST + 1) * S + A, "cost": "latent L2",
                    "gflop_per_plan": round(flops_per_plan() / 1e9, 3), "cem_elites": 50},
        "machine": {"cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads(),
                    "torch": torch.__version__, "python": sys.version.split()[0],
                    "vismpc_cpu_isa": "avx2 (forced)" if cpu_isa_limited() else "native"},
        "notes": [
            "Times are ms per plan: the best of --rounds alternating rounds, each the mean of --reps plans (other processes "
            "shared the 2 cores during the run; median_ms and max_ms show the interference). The roofline likewise uses "
            "the best time of each matmul.",
            "pytorch_mppi 0.9.1: MPPI(dynamics=plain fp32 step of the same MLP weights, running_cost=||z_t - z*|| per step, "
            "nx=36, noise_sigma=0.25*I (same std 0.5 as vismpc), num_samples=1000, horizon=10, lambda_=1/temperature, "
            "u_min=-1, u_max=1); one plan = reset() then 3 x command(state, shift_nominal_trajectory=False), "
            "i.e. 3 optimisation iterations over the same nominal sequence, each a full 1000 x 10 rollout. "
            "Its noise is i.i.d. per step (no beta filter) and it adds its action-perturbation cost.",
            "roofline_*_ms = H*M * sum over layer shapes (1000x38 @ 38x500, 1000x500 @ 500x500, 1000x500 @ 500x18) of the "
            "best time of that layer's matmul over several probes (torch.mm with either weight layout, F.linear, and the "
            "planner's own fused or addmm op) in that precision and thread count, interleaved with the planners' rounds: "
            "the plan's FLOPs at the best measured per-shape throughput, a lower bound on its time (matmul_* gives the "
            "GFLOP/s per shape and the probe that reached it). linear_path: the ops the rollout runs in each precision "
            "(the fused oneDNN ones only where they run for that dtype on this CPU, else addmm).",
            "bf16: vismpc's rollout casts the MLP weights to bfloat16 once and runs all rollout matmuls and activations in "
            "bfloat16; costs are accumulated in float32. bf16_plan_agreement is the max over 5 seeds of "
            "|c32(bf16 plan) - c32(fp32 plan)| / c32(fp32 plan), both plans scored by the fp32 objective.",
        ],
    }
    if not args.skip_cpu:
        cpu = torch.device("cpu")
        result.update(run_device(cpu, args.rounds, args.reps))
        result["profile_fp32"] = profile(cpu, "fp32")
        result["profile_bf16"] = profile(cpu, "bf16")
        result["pusher_success_fp32"] = pusher_success("fp32", args.episodes)
        result["pusher_success_bf16"] = pusher_success("bf16", args.episodes)
    if torch.cuda.is_available():
        cuda = torch.device("cuda")
        result["cuda"] = {"device": torch.cuda.get_device_name(0), **run_device(cuda, args.rounds, args.reps)}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(stamp(result), indent=2) + "\n")
    print(json.dumps({k: v for k, v in result.items() if not k.startswith(("profile", "notes"))}, indent=2))


if __name__ == "__main__":
    main()
