"""Issue 34 (4): the package built as a train's computer builds it, with colcon from package.xml and
setup.py, and the installed tsma_node run on a bag (`make test` builds .venv-colcon first)."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import dip_profile, make_bag

ROOT = Path(__file__).resolve().parents[1]
COLCON = ROOT / ".venv-colcon" / "bin" / "colcon"


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    if not COLCON.exists():
        pytest.fail(f"{COLCON} is missing: `make test` builds it (requirements-colcon.txt)")
    ws = tmp_path_factory.mktemp("ws")
    src = ws / "src" / "tsma_ros"
    src.mkdir(parents=True)
    # the package as a clone has it: its tracked files, not this checkout's venvs and outputs
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    for f in files:  # with their times, which the install keeps (numba's cache is keyed by them)
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, src / f)
    r = subprocess.run([str(COLCON), "--log-base", str(ws / "log"), "build", "--base-paths", str(ws / "src"),
                        "--build-base", str(ws / "build"), "--install-base", str(ws / "install"),
                        "--packages-select", "tsma_ros"], cwd=ws, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    installed = ws / "install" / "tsma_ros"
    # A train's computer compiles the kernel at the node's first start (about a minute); here the
    # checkout's compiled kernel of the same source is put beside the installed one instead, so
    # that CI does not pay that minute again
    site = next((installed / "lib").glob("python3*/site-packages"))
    cache = site / "tsma_ros" / "model" / "__pycache__"
    cache.mkdir(exist_ok=True)
    for f in (ROOT / "tsma_ros" / "model" / "__pycache__").glob("kernel.*.nb[ic]"):
        shutil.copy2(f, cache / f.name)
    return installed


def test_colcon_installs_the_package_where_ros_looks(installed):
    assert (installed / "share" / "ament_index" / "resource_index" / "packages" / "tsma_ros").exists()
    assert (installed / "share" / "tsma_ros" / "package.xml").exists()
    assert (installed / "share" / "tsma_ros" / "config" / "tsma.yaml").exists()
    for script in ("tsma_node", "tsma"):  # where `ros2 run tsma_ros ...` looks
        assert (installed / "lib" / "tsma_ros" / script).exists()


def test_the_installed_node_runs_on_a_bag(installed, tmp_path):
    site = next((installed / "lib").glob("python3*/site-packages"))
    env = dict(os.environ, PYTHONPATH=str(site), ROS_DOMAIN_ID=str(150 + os.getpid() % 50), PYTHONUNBUFFERED="1")
    # the installed copy is the one imported, not this checkout's
    where = subprocess.run([sys.executable, "-c", "import tsma_ros; print(tsma_ros.__file__)"], env=env,
                           capture_output=True, text=True, cwd=tmp_path).stdout
    assert where.startswith(str(site)), where
    make_bag(tmp_path / "bag", dip_profile(n=80, centre=40.0), noise=0.02)
    out = tmp_path / "out"
    node = subprocess.Popen([sys.executable, str(installed / "lib" / "tsma_ros" / "tsma_node"), "--ros-args",
                             "--params-file", str(installed / "share" / "tsma_ros" / "config" / "tsma.yaml"),
                             "-p", f"output_dir:={out}", "-p", "solver:=sleepers"], env=env, cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        end = time.monotonic() + 180
        log = ""
        os.set_blocking(node.stdout.fileno(), False)
        while "listening on" not in log and time.monotonic() < end and node.poll() is None:
            line = node.stdout.readline()
            log += line
            if not line:
                time.sleep(0.1)
        assert "listening on" in log, log
        played = subprocess.run([sys.executable, str(installed / "lib" / "tsma_ros" / "tsma"), "play",
                                 str(tmp_path / "bag")], env=env, cwd=tmp_path,
                                capture_output=True, text=True, timeout=120)
        assert played.returncode == 0, played.stderr
        end = time.monotonic() + 60
        while time.monotonic() < end and not ((out / "phases.csv").exists()
                                              and len((out / "phases.csv").read_text().splitlines()) >= 3):
            time.sleep(0.5)
    finally:
        node.send_signal(signal.SIGINT)
        code = node.wait(timeout=60)
    rows = (out / "phases.csv").read_text().splitlines()[1:]
    assert code == 0 and len(rows) == 2 and all(",inferred," in r for r in rows), rows
