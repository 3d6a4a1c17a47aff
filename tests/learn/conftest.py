import pytest

from .configs import tiny_config


@pytest.fixture
def tiny():
    return tiny_config
