import os

import numpy as np
import pytest
from hypothesis import settings

settings.register_profile("default", deadline=None, max_examples=25, derandomize=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session", autouse=True)
def _session_grids(tmp_path_factory):
    """Module- and session-scoped fixtures cache under a temporary folder too, never the project's grids/."""
    old = os.environ.get("HJVERIFY_GRIDS")
    os.environ["HJVERIFY_GRIDS"] = str(tmp_path_factory.mktemp("grids"))
    yield
    if old is None:
        os.environ.pop("HJVERIFY_GRIDS", None)
    else:
        os.environ["HJVERIFY_GRIDS"] = old


@pytest.fixture(autouse=True)
def _grids_in_tmp(tmp_path, monkeypatch):
    """Never write into the project's grids/ or runs/ from tests; progress lines only where a test asks."""
    monkeypatch.setenv("HJVERIFY_GRIDS", str(tmp_path / "grids"))
    monkeypatch.setenv("HJVERIFY_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("HJVERIFY_PROGRESS", "none")
