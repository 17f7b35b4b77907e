"""The alltracker teacher on checkpoints the test builds: both published layouts load strictly
(``alltracker.pth``: ``Net(16)``; ``alltracker_tiny.pth``: ``Net(16, use_basicencoder=True,
no_split=True)``), outputs are the model's with the reference's visibility (vis * conf),
refusals."""

from __future__ import annotations

import pytest
import torch

from teto_ros.models.alltracker import AllTracker
from teto_ros.models.checkpoint import save_alltracker_checkpoint
from teto_ros.train.teachers import AllTrackerTeacher, TeacherError, make_teacher


def _save(tmp_path, model, name):
    path = tmp_path / name
    save_alltracker_checkpoint(path, model)
    return path


@pytest.mark.parametrize("layout", [{}, {"encoder": "basic", "no_split": True}],
                         ids=["alltracker.pth", "alltracker_tiny.pth"])
def test_published_layouts_load_strictly(tmp_path, layout):
    torch.manual_seed(0)
    model = AllTracker(**layout)
    path = _save(tmp_path, model, "ck.pth")
    teacher = make_teacher({"name": "alltracker", "checkpoint": str(path), "device": "cpu"})
    assert isinstance(teacher, AllTrackerTeacher) and teacher.iters == 4
    got, want = teacher.model.state_dict(), model.state_dict()
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)
    assert teacher.model.encoder == layout.get("encoder", "convnext")


@pytest.mark.slow
def test_alltracker_teacher_matches_the_model(tmp_path):
    torch.manual_seed(0)
    # the tiny layout at a narrow width: the same code path, a cheap forward
    model = AllTracker(encoder="basic", no_split=True, dim=32, hdim=32, num_blocks=1).eval()
    teacher = AllTrackerTeacher(_save(tmp_path, model, "tiny.pth"), device="cpu")
    g = torch.Generator().manual_seed(1)
    rgb = torch.rand(1, 3, 3, 64, 64, generator=g) * 255
    out = teacher({"rgb": rgb})
    with torch.no_grad():
        flows, visconfs = model.forward_sliding(rgb, iters=4)
    assert out.flow.shape == (1, 3, 2, 64, 64)
    assert out.vis.shape == out.conf.shape == (1, 3, 64, 64)
    assert torch.allclose(out.flow, flows, atol=1e-4)
    assert torch.allclose(out.conf, visconfs[:, :, 1], atol=1e-5)
    assert torch.allclose(out.vis, visconfs[:, :, 0] * visconfs[:, :, 1], atol=1e-5)
    assert not any(p.requires_grad for p in teacher.model.parameters())


def test_alltracker_teacher_refusals(tmp_path):
    with pytest.raises(TeacherError, match="give a local AllTracker checkpoint"):
        make_teacher({"name": "alltracker"})
    with pytest.raises(TeacherError, match="does not exist"):
        make_teacher({"name": "alltracker", "checkpoint": str(tmp_path / "none.pth")})
    model = AllTracker(encoder="basic", no_split=True, dim=32, hdim=32, num_blocks=1)
    sd = {k: v for k, v in model.state_dict().items() if not k.startswith("flow_head")}
    torch.save({"model": sd}, tmp_path / "broken.pth")
    with pytest.raises(TeacherError, match="flow_head"):
        make_teacher({"name": "alltracker", "checkpoint": str(tmp_path / "broken.pth")})
    with pytest.raises(TeacherError, match="iters must be >= 1"):
        make_teacher(
            {"name": "alltracker", "checkpoint": str(tmp_path / "broken.pth"), "iters": 0}
        )
