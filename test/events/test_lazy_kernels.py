"""The one lazy loader of the numba kernel modules: built once, a failure kept as a reason."""

from teto_ros.events import codec_kernels, lazy_kernels, stack_kernels
from teto_ros.motion import flowviz
from teto_ros.vfi import splat_kernels


def test_built_once_and_warmed_once():
    calls = []
    lk = lazy_kernels.LazyKernels(lambda: calls.append("build") or {"f": len},
                                  warm=lambda k: calls.append(("warm", sorted(k))))
    assert lk.load() == {"f": len} and lk.load() is lk.load()
    assert calls == ["build", ("warm", ["f"])]
    assert lk.error() is None and lk.compile_seconds() >= 0


def test_a_failure_is_remembered_with_its_reason():
    calls = []

    def build():
        calls.append(1)
        raise ImportError("No module named 'numba'")

    lk = lazy_kernels.LazyKernels(build)
    assert lk.load() is None and lk.load() is None
    assert calls == [1]
    assert lk.error() == "ImportError: No module named 'numba'"
    assert lk.compile_seconds() is None


def test_every_kernel_module_uses_the_shared_loader():
    for mod in (codec_kernels, stack_kernels, splat_kernels):
        assert isinstance(mod._KERNELS, lazy_kernels.LazyKernels), mod.__name__
    assert isinstance(flowviz._KERNEL, lazy_kernels.LazyKernels)
    assert codec_kernels._STATE is codec_kernels._KERNELS.state   # tests patch _STATE
