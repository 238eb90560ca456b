import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

# Under pytest-xdist (`make test` runs one worker per core) each worker and every process it
# starts (env workers, Ray) is pinned to its own core: without it the workers' torch threads
# and env processes contend for both cores and the suite takes longer than on one worker.
_WORKER = os.environ.get("PYTEST_XDIST_WORKER", "")
if _WORKER.startswith("gw") and hasattr(os, "sched_setaffinity"):  # Linux
    _cores = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {_cores[int(_WORKER[2:]) % len(_cores)]})


def pytest_collection_modifyitems(items):
    """The `slow` tests first (a stable sort): with one xdist worker per core, a long test
    started last would run alone while the other core idles."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(scope="session")
def mt10_demos(tmp_path_factory) -> Path:
    """Real scripted demos: 3 per MT10 task (about 3 s)."""
    from chunkrl.data.collect import CollectConfig, collect_demos

    out = tmp_path_factory.mktemp("demos") / "mt10_3.h5"
    collect_demos(CollectConfig(env="metaworld/mt10", out=out, episodes_per_task=3, num_workers=2))
    return out


@pytest.fixture
def tiny_unet():
    """A tiny UNet denoiser sampled by DDIM-10, for the tests that exercise them (the
    diffusion family's defaults are the MLP and DDPM-30)."""
    from chunkrl.policies.diffusion import DiffusionSettings

    return DiffusionSettings(
        denoiser="unet", unet_dims=(16, 32), time_dim=16, sampler="ddim", sample_steps=10
    )
