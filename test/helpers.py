"""Short synthetic drives for fast tests."""

from pathlib import Path

import numpy as np

from tsma_ros import profiles, synthetic
from tsma_ros.config import make_config


def dip_profile(n=80, centre=40.0, width=2.5, depth=0.35, base=60e6, name="dip"):
    i = np.arange(n, dtype=float)
    k = base + profiles.gaussian_bump(i, centre, width, -depth * base * width * np.sqrt(2 * np.pi))
    return profiles.Profile(name, k, 0.545, 0.0)


def fast_config(population=30, **sections):
    over = {"ce": {"population": population, "elite": 6, "max_runs": 3, "max_retries": 0}}
    for k, v in sections.items():
        over.setdefault(k, {}).update(v)
    return make_config(over)


def make_bag(path: Path, profile=None, noise=0.01, seed=0, corrupt=None, speed_kmh=120.0, fidelity="reference",
             measured_load=None):
    """Simulate a drive over the profile and write it; corrupt(drive) -> imu_recorded mask or None.

    The truth is the converged reference unless a test of a mechanism needs the inference model
    itself (``fidelity="inference"``)."""
    prof = profile or dip_profile()
    cfg = make_config()
    drive = synthetic.simulate_drive(prof, cfg, speed_kmh, noise, seed, fidelity=fidelity)
    mask = corrupt(drive) if corrupt else None
    synthetic.write_bag(drive, prof, path, cfg.integrator.dt, mask, measured_load=measured_load)
    return prof, drive


def browser_dom(page: Path, profile_dir: Path) -> str:
    """The page's DOM after its scripts ran, in a real headless chromium (the test skips without one)."""
    import shutil
    import subprocess

    import pytest

    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("no chromium installed (apt-get install chromium)")
    return subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                           "--disable-background-networking", "--disable-component-update", "--disable-sync",
                           f"--user-data-dir={profile_dir}", "--dump-dom", page.as_uri()],
                          capture_output=True, text=True, timeout=120).stdout
