import os
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")


@pytest.fixture(scope="session")
def mt10_demos(tmp_path_factory) -> Path:
    """Real scripted demos: 3 per MT10 task (about 3 s)."""
    from chunkrl.data.collect import CollectConfig, collect_demos

    out = tmp_path_factory.mktemp("demos") / "mt10_3.h5"
    collect_demos(CollectConfig(env="metaworld/mt10", out=out, episodes_per_task=3, num_workers=2))
    return out
