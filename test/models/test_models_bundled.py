"""The bundled checkpoint: labelled, small, loaded by ``backend: teto`` by default."""

import numpy as np

from teto_ros.models.bundled import BUNDLED_CHECKPOINT, bundled_checkpoint
from teto_ros.models.checkpoint import load_teto_checkpoint
from teto_ros.motion.base import get_backend


def test_bundled_checkpoint_is_labelled_and_small():
    path = bundled_checkpoint()
    assert path == BUNDLED_CHECKPOINT and path.stat().st_size <= 15 * 2**20
    model = load_teto_checkpoint(path)  # weights-only, strict
    label = model.config.extra["bundle"]
    for key in ("what", "data", "teacher", "steps", "config", "command", "validation"):
        assert key in label, key
    assert label["teacher"] == "frames" and model.config.encoder == "basic"
    assert (path.parent / "teto_tiny_cpu.log.jsonl").is_file()
    assert (path.parent / "teto_tiny_cpu.yaml").is_file()


def test_teto_backend_uses_the_bundled_checkpoint_without_one(caplog):
    est = get_backend("teto", device="cpu", cpu_max_side=0, cpu_max_rate_hz=0, adaptive_rate=False,
                      max_queries=0)
    assert str(est.checkpoint) == str(BUNDLED_CHECKPOINT) and not est.random_weights
    assert "bundled" in caplog.text
    est.reset(160, 128)
    rng = np.random.default_rng(0)
    for k in range(3):
        out = est.step(rng.random((128, 160, 10), dtype=np.float32), 1_000_000 * (k + 1))
    assert out.flow.shape == (128, 160, 2) and np.isfinite(out.flow).all()
