"""``teto bench vfi-diffusion``: TETO-VFI denoising steps/s, training step time, peak memory.

Runs the real code paths (conditioning, sampler, LoRA training step with the trajectory
attention loss) on a model folder: by default a tiny random one built in a temporary folder
(:mod:`teto_ros.vfi.diffusion.tiny`; its numbers say nothing about the 1.3B model), or
``--model-dir`` for real weights. Peak memory: CPU process peak RSS (reset before each
measurement), CUDA ``max_memory_allocated``. Prints JSON.
"""

from __future__ import annotations

import json
import tempfile
import time

__all__ = ["register", "run"]


def register(subparsers) -> None:
    """Add ``teto bench vfi-diffusion``.

    Args:
        subparsers: the bench subparsers.
    """
    p = subparsers.add_parser("vfi-diffusion",
                              help="TETO-VFI diffusion steps/s, train step and peak memory")
    p.add_argument("--json", action="store_true", help="print one JSON line")
    p.add_argument("--model-dir", default="", help="model folder (default: tiny random model)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    p.add_argument("--size", default="96x64", help="WIDTHxHEIGHT, multiples of 16")
    p.add_argument("--targets", type=int, default=3, help="target frames per interval")
    p.add_argument("--steps", type=int, default=4, help="denoising steps timed")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run the benchmark and print its JSON.

    Args:
        args: parsed arguments.

    Returns:
        0.
    """
    import torch

    from teto_ros.bench import host_info, parse_sizes
    from teto_ros.bench.model import _peak_mib, _reset_peak, _sync
    from teto_ros.vfi.diffusion import require
    from teto_ros.vfi.diffusion.attention import TrajectoryQueries, install_trajectory_processor
    from teto_ros.vfi.diffusion.lora import attach_lora
    from teto_ros.vfi.diffusion.pipeline import (
        load_vfi_model,
        predict_velocity,
        prepare_clip,
        sample,
    )
    from teto_ros.vfi.diffusion.tiny import build_tiny_model_dir, tiny_config

    try:
        require()
    except ImportError as exc:
        raise ValueError(str(exc)) from None
    if args.threads:
        torch.set_num_threads(args.threads)
    ((w, h),) = parse_sizes(args.size, min_side=16, what="--size")
    if w % 16 or h % 16:
        raise ValueError(f"--size {args.size}: width and height must be multiples of 16")
    dev = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available()
                       else ("cpu" if args.device == "auto" else args.device))
    dtype = torch.bfloat16 if dev.type == "cuda" else torch.float32
    with tempfile.TemporaryDirectory() as tmp:
        tiny = not args.model_dir
        model_dir = build_tiny_model_dir(tmp) if tiny else args.model_dir
        vm = load_vfi_model(model_dir, dev, dtype, "", tiny_config() if tiny else None)
    k = int(args.targets)
    g = torch.Generator().manual_seed(0)
    x0, x1 = (torch.rand(3, h, w, generator=g) * 2 - 1 for _ in range(2))
    flows = torch.zeros(k, h, w, 2)
    flows[..., 0] = 2.0
    masks = torch.zeros(k, h, w, dtype=torch.bool)
    masks[:, h // 4: h // 2, w // 4: w // 2] = True
    tau = torch.linspace(0, 1, k + 2)[1:-1]
    clip = prepare_clip(vm, x0.to(dev), x1.to(dev), tau.to(dev), flows.to(dev),
                        flows.to(dev), masks.to(dev))
    sample(vm, clip, 1, 1.0, torch.Generator().manual_seed(0))  # warm-up
    _reset_peak(dev)
    _sync(dev)
    t0 = time.perf_counter()
    sample(vm, clip, args.steps, 1.0, torch.Generator().manual_seed(0))
    _sync(dev)
    infer_s = time.perf_counter() - t0
    infer_peak = _peak_mib(dev)
    # one training step: LoRA + attention loss at layer 18 (64 queries per direction)
    model = vm.transformer
    attach_lora(model)
    model.train()
    proc = install_trajectory_processor(model)
    n_t, gh, gw = k + 2, clip.prior.shape[3] // 2, clip.prior.shape[4] // 2
    n = 64
    tok = torch.randint(0, gh * gw, (2 * n,), generator=g)
    tok[n:] += (n_t - 1) * gh * gw
    qs = TrajectoryQueries((n_t, gh, gw), tok, torch.rand(2 * n, n_t, 2, generator=g) * gw,
                           torch.ones(2 * n, n_t, dtype=torch.bool),
                           torch.cat([torch.zeros(n), torch.ones(n)]).long())
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4)
    times = []
    _reset_peak(dev)
    for _ in range(3):
        _sync(dev)
        t0 = time.perf_counter()
        proc.set_queries(qs)
        sigma = torch.rand(1, generator=g).to(dev)
        noise = torch.randn(clip.prior.shape, generator=g).to(dev)
        xs = (1 - sigma) * clip.prior + sigma * noise
        v = predict_velocity(vm, xs, clip.cond, sigma, clip.image_embeds)
        loss = torch.mean((v - (noise - clip.prior)) ** 2) + 0.01 * proc.loss
        opt.zero_grad()
        loss.backward()
        opt.step()
        _sync(dev)
        times.append(time.perf_counter() - t0)
    report = {
        "target": "vfi_diffusion", "host": host_info(), "device": str(dev),
        "gpu": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "no GPU was lent",
        "model": "tiny random (19 layers, 12 heads x 12)" if tiny else str(args.model_dir),
        "width": w, "height": h, "targets": k, "latent_frames": k + 2,
        "tokens": int(n_t * gh * gw), "torch_threads": torch.get_num_threads(),
        "denoise_steps": args.steps, "denoise_steps_per_s": round(args.steps / infer_s, 3),
        "denoise_peak_mib": None if infer_peak is None else round(infer_peak, 1),
        "train_step_s_median": round(sorted(times)[1], 4),
        "train_peak_mib": None if _peak_mib(dev) is None else round(_peak_mib(dev), 1),
    }
    print(json.dumps(report) if args.json else json.dumps(report, indent=2))
    return 0
