import os
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MPLBACKEND", "Agg")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="session")
def cfg():
    from tsma_ros.config import make_config

    return make_config()


# `make test` runs two workers (pytest-xdist, --dist loadgroup), a test file to a worker so that its
# module fixtures are built once. The files whose tests start processes that talk over DDS or to a
# dask scheduler share one group: they run one at a time (each test its own ROS_DOMAIN_ID, each
# cluster its own ports), beside the numerical tests on the other worker.
PROCESS_FILES = {"test_node.py", "test_colcon.py", "test_joint.py", "test_trackmap.py"}


def pytest_configure(config):
    config.addinivalue_line("markers", "xdist_group(name): the tests of one name run on one xdist worker")


def pytest_collection_modifyitems(config, items):
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group("processes" if name in PROCESS_FILES else name))
