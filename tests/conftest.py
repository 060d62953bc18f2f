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
def _compilation_cache(tmp_path_factory):
    """JAX's persistent compilation cache in this process's temporary folder: tests that build the same programs
    (the compiled trainer's updates, the solver's kernels on the same grids) compile them once per worker. One
    folder per xdist worker, since JAX writes its entries without a lock and a half-written one read by another
    process is a warning (an error here). Nothing outlives the run's temporary folders; the library itself leaves
    JAX's defaults alone."""
    import jax

    folder = tmp_path_factory.getbasetemp() / "jax-compilation-cache"
    folder.mkdir(exist_ok=True)
    old = {k: getattr(jax.config, k) for k in ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                                                "jax_persistent_cache_min_entry_size_bytes")}
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    yield
    for k, v in old.items():
        jax.config.update(k, v)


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


@pytest.fixture(scope="module")
def _module_grids(tmp_path_factory):
    return tmp_path_factory.mktemp("module-grids")


@pytest.fixture(autouse=True)
def _grids_in_tmp(request, tmp_path, monkeypatch):
    """Never write into the project's grids/ or runs/ from tests; progress lines only where a test asks.

    Each test gets its own empty cache folder, unless its module sets ``SHARE_GRIDS = True``: then the module's
    tests share one (still never the project's), so what they derive from the cache — invariant sets, kernels,
    certified samples, solutions, all keyed by what they were computed from — is computed once per module. A test
    about the cache itself (what is computed, written or found) belongs in a module that does not share."""
    shared = getattr(request.module, "SHARE_GRIDS", False)
    grids = request.getfixturevalue("_module_grids") if shared else tmp_path / "grids"
    monkeypatch.setenv("HJVERIFY_GRIDS", str(grids))
    monkeypatch.setenv("HJVERIFY_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("HJVERIFY_PROGRESS", "none")

