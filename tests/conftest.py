import numpy as np
import pytest

from goalgrasp_data.synth.catalogue import load_catalogue
from goalgrasp_data.synth.compose import SynthConfig, make_scene


@pytest.fixture(scope="session", autouse=True)
def _temp_data_cache(tmp_path_factory):
    """The tests (and the CLI subprocesses they start) keep the project's cache (template cache,
    ultralytics settings) in a temporary folder, never in the user's ``~/.cache``."""
    mp = pytest.MonkeyPatch()
    mp.setenv("GG_DATA_CACHE", str(tmp_path_factory.mktemp("gg-data-cache")))
    yield
    mp.undo()


@pytest.fixture(scope="session")
def catalogue():
    return load_catalogue()


@pytest.fixture(scope="session")
def scenes(catalogue):
    """A few generated scenes of each type (in memory), shared by the synth tests."""
    cfg = SynthConfig()
    out = {}
    for mix in ("single", "multi", "occluded"):
        out[mix] = [make_scene(catalogue, cfg, seed=11, index=i, mix=mix) for i in range(3)]
    return out


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
