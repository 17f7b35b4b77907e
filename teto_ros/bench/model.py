"""``teto bench model``: TETO forward cost (16-frame window) and streaming per-frame cost.

For each size HxW: a batch forward of one window (S=16 event stacks of B bins, K
iterations) split into encoder time (ConcentrationNet + ConvNeXt for 16 frames) and
window-update time, peak memory (CPU: process peak RSS over the run, reset before each
measurement through /proc/self/clear_refs; CUDA: torch.cuda.max_memory_allocated), and
the steady-state streaming cost of one new frame (one encoder pass + one update of the
full window) measured on a stream primed with 15 encoded frames. Random weights are
used unless --checkpoint is given (the cost does not depend on the weights).
CUDA runs under bf16 autocast.
"""

from __future__ import annotations

import json
import os
import sys
import time

from teto_ros.bench import mib, parse_sizes

__all__ = ["register", "run"]


def _rss_mib(field: str) -> float | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return mib(int(line.split()[1]) * 1024)  # the kernel reports kB (KiB)
    except OSError:
        return None
    return None


def _reset_peak(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
    else:
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")  # resets VmHWM (peak RSS) to the current RSS
        except OSError:
            pass


def _peak_mib(device) -> float | None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)
        return mib(torch.cuda.max_memory_allocated(device))
    return _rss_mib("VmHWM")


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run(args) -> int:
    """Run ``teto bench model``: print the JSON report.

    Args:
        args: the parsed command line (:func:`register`).

    Returns:
        The exit code.
    """
    import torch

    from teto_ros.models.alltracker_blocks import Padder
    from teto_ros.models.inference import StreamingTracker, autocast_context, resolve_device
    from teto_ros.models.teto import TETO, TETOConfig

    device = resolve_device(args.device)
    if args.threads:
        torch.set_num_threads(int(args.threads))
    sizes = parse_sizes(args.sizes, min_side=8)
    if args.checkpoint:
        from teto_ros.models.checkpoint import load_teto_checkpoint

        model = load_teto_checkpoint(args.checkpoint)
    else:
        torch.manual_seed(0)
        model = TETO(TETOConfig(B=args.bins, variant=args.variant))
    model = model.to(device).eval()
    cfg = model.config
    S = model.seqlen
    iters = int(args.iters or cfg.iters)
    result = {
        "target": "model",
        "device": str(device),
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda"
        else os.uname().machine,
        "dtype": "bf16-autocast" if device.type == "cuda" else "float32",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpus": os.cpu_count(),
        "variant": cfg.variant,
        "bins": cfg.B,
        "window": S,
        "stride": S // 2,
        "iters": iters,
        "weights": "checkpoint" if args.checkpoint else "random",
        "params": {
            "total": sum(p.numel() for p in model.parameters()),
            "concentration": sum(p.numel() for p in model.concentration.parameters())
            if model.concentration is not None else 0,
            "alltracker": sum(p.numel() for p in model.tracker.parameters()),
        },
        "sizes": [],
    }
    gen = torch.Generator().manual_seed(0)
    for w, h in sizes:
        entry = {"size": f"{w}x{h}", "padded": "x".join(str(v) for v in Padder(h, w).padded)}
        stacks = torch.rand(S, cfg.B, h, w, generator=gen).to(device)
        padder = Padder(h, w)
        with torch.no_grad(), autocast_context(device):
            # warm-up (small: one frame through the encoder)
            model.embed(stacks[:1], padder)
            _sync(device)
            _reset_peak(device)
            rss0 = _rss_mib("VmRSS")
            c0 = time.process_time()
            t0 = time.perf_counter()
            fm = model.embed(stacks, padder)
            _sync(device)
            t1 = time.perf_counter()
            fl, vc = model.tracker.track_fmaps(fm[None], padder, iters)
            _sync(device)
            t2 = time.perf_counter()
            entry["forward_window_s"] = round(t2 - t0, 4)
            entry["forward_window_cpu_s"] = round(time.process_time() - c0, 3)  # all threads
            entry["encode_16_s"] = round(t1 - t0, 4)
            entry["update_window_s"] = round(t2 - t1, 4)
            entry["frames_per_s_batch"] = round(S / (t2 - t0), 3)
            entry["peak_mem_mib"] = round(_peak_mib(device) or -1, 1)
            if device.type != "cuda" and rss0 is not None:
                entry["peak_mem_over_start_mib"] = round(entry["peak_mem_mib"] - rss0, 1)
            del fl, vc
            # streaming steady state: 15 frames already encoded, push the 16th
            stream = StreamingTracker(model, iters=iters, device=device)
            stream.padder = padder
            feats = [fm[i : i + 1] for i in range(S - 1)]
            stream.prime(feats)
            _reset_peak(device)
            c3 = time.process_time()
            t3 = time.perf_counter()
            stream.push(stacks[S - 1])
            _sync(device)
            t4 = time.perf_counter()
            entry["stream_frame_s"] = round(t4 - t3, 4)
            entry["stream_frame_cpu_s"] = round(time.process_time() - c3, 3)
            entry["stream_peak_mem_mib"] = round(_peak_mib(device) or -1, 1)
            entry["stream_max_rate_hz"] = round(1.0 / (t4 - t3), 3)
            # output of frame t right after frame t
            entry["stream_latency_s"] = entry["stream_frame_s"]
            entry["load_avg_1min"] = round(os.getloadavg()[0], 2)  # other jobs inflate wall times
            del fm, feats, stream
        result["sizes"].append(entry)
        print(f"# bench model {entry['size']}: {json.dumps(entry)}", file=sys.stderr, flush=True)
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0


def register(subparsers) -> None:
    """Add the ``bench model`` subcommand.

    Args:
        subparsers: the argparse subparsers action to add it to.
    """
    p = subparsers.add_parser("model", help="TETO model forward / streaming cost and peak memory")
    p.add_argument("--json", action="store_true", help="print one JSON line")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (CUDA uses bf16 "
                                                   "autocast)")
    p.add_argument("--sizes", default="512x384,640x480", help="comma-separated WIDTHxHEIGHT list")
    p.add_argument("--iters", type=int, default=0, help="refinement iterations K (default: the "
                                                        "model's, 4)")
    p.add_argument("--bins", type=int, default=10, help="event-stack bins B (random-weight model)")
    p.add_argument("--variant", default="concentnet", choices=["concentnet", "no_concentnet"])
    p.add_argument("--checkpoint", default="",
                   help="teto_ros checkpoint (default: random weights)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: torch's)")
    p.set_defaults(func=run)
