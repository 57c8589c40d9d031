import pytest

import lalo


@pytest.fixture(scope="session")
def robot():
    return lalo.load_robot("tiangong2pro")
