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
# module fixtures are built once. The files whose tests start processes that talk over DDS share one
# group, and those that start dask clusters another: each group runs one test at a time (each test
# its own ROS_DOMAIN_ID, each cluster its own ports), beside the other tests on the other worker.
GROUPS = {"test_node.py": "ros", "test_colcon.py": "ros", "test_joint.py": "dask", "test_trackmap.py": "dask"}


def pytest_configure(config):
    config.addinivalue_line("markers", "xdist_group(name): the tests of one name run on one xdist worker")


def pytest_collection_modifyitems(config, items):
    for item in items:
        item.add_marker(pytest.mark.xdist_group(GROUPS.get(item.path.name, item.path.name)))
    # the two groups are the longest (dask 4-5 min, DDS 3 min of the suite's 11): given first, one to
    # each worker, the rest fill in beside them; given last, one worker ran on alone
    first = {"dask": 0, "ros": 1}
    items.sort(key=lambda item: first.get(GROUPS.get(item.path.name, ""), 2))


@pytest.fixture(autouse=True)
def _one_compiled_thread_beside_the_other_worker(request):
    """Under two workers a numerical test's kernels run on one thread: two workers of two threads
    each on two cores ran the heaviest tests at half their speed. The process tests keep every
    thread (their nodes and clusters are separate processes, whose threads are their own)."""
    if "PYTEST_XDIST_WORKER" not in os.environ or request.node.path.name in GROUPS:
        yield
        return
    import numba

    before = numba.get_num_threads()
    numba.set_num_threads(1)
    yield
    numba.set_num_threads(before)
