"""Set-up shared by the training tests: a tiny student config, a simulated corpus."""

from __future__ import annotations

#: the smallest TETO student the trainer accepts (basic encoder, one block, 16 channels)
TINY_MODEL = {
    "B": 4,
    "seqlen": 4,
    "iters": 1,
    "encoder": "basic",
    "no_split": True,
    "dim": 16,
    "hdim": 16,
    "num_blocks": 1,
    "base_channels": 4,
}


def simulate_corpus(out, scenes: int, width: int, height: int, frames: int, *, val: int = 0,
                    fps: tuple[float, float] | None = None, seed: int | None = None,
                    bag: bool = True) -> list[str]:
    """Run ``teto simulate --corpus`` into ``out`` (asserting exit 0).

    Args:
        out: the corpus folder.
        scenes: ``--corpus`` (scenes in all).
        width: ``--width``.
        height: ``--height``.
        frames: ``--corpus-frames``.
        val: ``--val`` (validation scenes among them).
        fps: ``--frame-rate-range LO HI``.
        seed: ``--seed``.
        bag: False adds ``--no-bag``.

    Returns:
        The argv it ran (to run it again).
    """
    from teto_ros.cli import main

    argv = ["simulate", "--corpus", str(scenes), "--out", str(out), "--width", str(width),
            "--height", str(height), "--corpus-frames", str(frames), "--no-progress"]
    if val:
        argv += ["--val", str(val)]
    if fps is not None:
        argv += ["--frame-rate-range", f"{fps[0]:g}", f"{fps[1]:g}"]
    if seed is not None:
        argv += ["--seed", str(seed)]
    if not bag:
        argv.append("--no-bag")
    assert main(argv) == 0, argv
    return argv
