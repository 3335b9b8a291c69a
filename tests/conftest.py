import numpy as np
import pytest

from fjm_codegen.config import schema as config


@pytest.fixture(scope="session")
def paper():
    return config.load()


@pytest.fixture(scope="session")
def three_link():
    return config.load(config.preset_path("three_link"))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
