"""The alltracker teacher on a checkpoint the test builds: strict loading, the reference's
visibility (vis * conf), refusals."""

from __future__ import annotations

import pytest
import torch

from teto_ros.models.alltracker import AllTracker
from teto_ros.models.checkpoint import save_alltracker_checkpoint
from teto_ros.train.teachers import AllTrackerTeacher, TeacherError, make_teacher


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    torch.manual_seed(0)
    model = AllTracker().eval()
    path = tmp_path_factory.mktemp("ck") / "alltracker.pth"
    save_alltracker_checkpoint(path, model)
    return path, model


def test_alltracker_teacher_matches_the_model(ckpt):
    path, model = ckpt
    teacher = make_teacher({"name": "alltracker", "checkpoint": str(path), "device": "cpu"})
    assert isinstance(teacher, AllTrackerTeacher) and teacher.iters == 4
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


def test_alltracker_teacher_refusals(ckpt, tmp_path):
    path, model = ckpt
    with pytest.raises(TeacherError, match="give a local AllTracker checkpoint"):
        make_teacher({"name": "alltracker"})
    with pytest.raises(TeacherError, match="does not exist"):
        make_teacher({"name": "alltracker", "checkpoint": str(tmp_path / "none.pth")})
    sd = {k: v for k, v in model.state_dict().items() if not k.startswith("flow_head")}
    torch.save({"model": sd}, tmp_path / "broken.pth")
    with pytest.raises(TeacherError, match="flow_head"):
        make_teacher({"name": "alltracker", "checkpoint": str(tmp_path / "broken.pth")})
