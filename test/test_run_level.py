"""The run's level solved along the whole run (trackmap/run_level.py) and its grading
(inference/quality.py): the measures against analytic signals and sampled noise, the deflection's
Jacobian against the full beam, the posterior's two routes against each other, and one pass over
uneven rail against the converged truth."""

from __future__ import annotations

import numpy as np
import pytest

from tsma_ros import profiles, synthetic
from tsma_ros.config import make_config
from tsma_ros.inference import quality
from tsma_ros.inference.rail_level import static_deflection
from tsma_ros.model import irregularity as irr
from tsma_ros.trackmap import run_level


def test_a_sine_is_graded_as_its_amplitude_and_a_short_run_is_said_too_short() -> None:
    c = np.arange(0.0, 400.0, 0.25)
    a = 1e-3
    g = quality.grade(c, a * np.sin(2 * np.pi * c / 10.0), None, 200.0, ("D1",))
    assert [x.start_m for x in g] == [0.0, 200.0]
    for x in g:
        assert x.std == pytest.approx(a / np.sqrt(2), rel=0.02)  # a 10 m wave is inside D1's pass band
        assert abs(x.peak) == pytest.approx(a, rel=0.03)
    # a 50 m wave is D2's, not D1's
    d = quality.grade(c, a * np.sin(2 * np.pi * c / 50.0), None, 200.0, ("D1", "D2"))
    assert d[0].std < 0.1 * a and d[2].std == pytest.approx(a / np.sqrt(2), rel=0.1)
    short = quality.grade(np.arange(0.0, 40.0, 0.25), a * np.sin(2 * np.pi * np.arange(0.0, 40.0, 0.25) / 10.0),
                          None, 200.0, ("D1",))
    assert len(short) == 1 and np.isnan(short[0].std) and "too short" in short[0].note
    assert short[0].covered_m == pytest.approx(34.0, abs=0.5)


def test_the_measures_sigma_matches_the_spread_of_sampled_levels() -> None:
    rng = np.random.default_rng(3)
    c = np.arange(0.0, 200.0, 0.25)
    base = 1e-3 * np.sin(2 * np.pi * c / 8.0) + 0.6e-3 * np.sin(2 * np.pi * c / 17.0 + 1.0)
    s = 2e-4  # white, independent noise on every point
    g = quality.grade(c, base, lambda G: s**2 * (G.T @ G), 200.0, ("D1",))[0]
    draws = [quality.grade(c, base + s * rng.standard_normal(c.size), None, 200.0, ("D1",))[0] for _ in range(300)]
    assert np.std([d.std for d in draws]) == pytest.approx(g.std_sd, rel=0.2)
    # the peak's sigma is that of the level's value at its chainage (the segment's mean taken out)
    m = (c >= c[0] + quality.EDGE_M) & (c <= c[-1] - quality.EDGE_M)
    j = int(np.flatnonzero(c == g.peak_at_m)[0])

    def at_peak(y: np.ndarray) -> float:
        f = irr.band_passed(irr.Irregularity(c, y))
        return float(f[j] - np.mean(f[m]))

    assert at_peak(base) == pytest.approx(g.peak)
    assert np.std([at_peak(base + s * rng.standard_normal(c.size)) for _ in range(300)]) == pytest.approx(
        g.peak_sd, rel=0.2)


def test_the_deflection_jacobian_matches_the_full_beam() -> None:
    cfg = make_config()
    rng = np.random.default_rng(1)
    lnk = np.log(60e6) + 0.3 * rng.standard_normal(120)
    Ls = cfg.track.sleeper_spacing
    c = np.arange(20.0, 45.0, 0.25)
    base, J = run_level._deflection_jacobian(lnk, 0.0, Ls, c, cfg)
    np.testing.assert_allclose(base, static_deflection(np.exp(lnk), c, cfg), rtol=1e-3, atol=1e-9)
    J = J.toarray()
    for s in (50, 61, 70):
        lp = lnk.copy()
        lp[s] += 1e-3
        direct = (static_deflection(np.exp(lp), c, cfg) - static_deflection(np.exp(lnk), c, cfg)) / 1e-3
        np.testing.assert_allclose(J[:, s], direct, rtol=0.02, atol=1e-3 * np.max(np.abs(direct)))


def test_an_imu_gap_ends_the_levels_run() -> None:
    from tsma_ros.trackmap import passdata

    n = 3000
    valid = np.ones(n, bool)
    valid[1000:1003] = False  # a short dropout: bridged, as the phases bridge it
    valid[2000:2100] = False  # a gap: two runs of the level
    run = passdata.Run(0, 1e-3, np.linspace(0.0, 100.0, n), np.zeros(n), valid)
    pd = passdata.PassData({}, 2e-3, [run])
    runs, notes = run_level.split_runs(pd, max_gap_samples=5)
    assert [r.runs[0].acc.size for r in runs] == [2000, 900]
    assert runs[1].runs[0].t0_ns == int(round(2100 * 1e-3 * 1e9))
    assert len(notes) == 1 and "100 samples at 66.7 m" in notes[0]


@pytest.fixture(scope="module")
def uneven_pass(tmp_path_factory):
    """One pass at 120 km/h over 60 m of uneven rail (the low spectrum x0.5), converged truth,
    2e-3 m/s^2 sensor floor, through `tsma replay --solver sleepers`."""
    from tsma_ros.replay import replay

    cfg = make_config()
    prof = profiles.field_like(cfg.track, length_m=60.0, seed=7)
    level = irr.generate("low", -4.0, 64.0, seed=1, scale=0.5)
    d = synthetic.simulate_drive(prof, cfg, 120.0, 0.0, 1001, irregularity=level, noise_abs=2e-3)
    work = tmp_path_factory.mktemp("run_level")
    synthetic.write_bag(d, prof, work / "bag", cfg.integrator.dt)
    summary = replay(work / "bag", work / "out", cfg, solver="sleepers", progress=False, map_db=work / "map.sqlite",
                     track_id="t")
    return cfg, prof, level, work / "out", summary


def test_one_pass_level_solved_along_the_run_follows_the_truth(uneven_pass) -> None:
    cfg, prof, level, out, summary = uneven_pass
    assert any("solved along the run" in n for n in summary.geometry_notes)
    # on uneven rail one pass cannot split the level from the support: profile.csv stays the phases'
    assert not summary.profile_notes and summary.run_solve_s == 0.0
    g = np.genfromtxt(out / "geometry.csv", delimiter=",", names=True)
    c, y, sd = g["chainage_m"], g["level_m"], g["stddev_m"]
    assert np.all(np.diff(c) > 0) and np.all(sd > 0)
    truth = synthetic.loaded_level(prof, cfg, level, c)
    inner = (c > c[0] + 3.0) & (c < c[-1] - 3.0)
    e, t = (irr.band_passed(irr.Irregularity(c, v)) for v in (y, truth))
    # the targets for one pass (this pass: 0.99 and 0.17; with the map's solve settings 0.88
    # and 0.48)
    assert np.corrcoef(e[inner], t[inner])[0, 1] >= 0.9
    assert np.std((e - t)[inner]) / np.std(t[inner]) <= 0.35
    q = np.genfromtxt(out / "quality.csv", delimiter=",", names=True, dtype=None, encoding=None)
    assert list(q.dtype.names) == list(quality.COLUMNS)
    assert set(np.atleast_1d(q["band"])) == {"D1", "D2"}
    assert all("too short" in n for n in np.atleast_1d(q["note"]))  # 50 m of a 200 m segment: under 140 m for D2


def test_the_posterior_gives_the_same_variance_by_either_route(uneven_pass) -> None:
    from tsma_ros.trackmap import passdata

    cfg, _, _, out, summary = uneven_pass
    pd = summary.pass_data
    assert isinstance(pd, passdata.PassData)
    # the run's first 600 samples (20 m) suffice, and cost a fifth
    r0 = pd.runs[0]
    short = passdata.PassData(pd.config, pd.noise_sd, [passdata.Run(r0.t0_ns, r0.dt, r0.chainage[:600], r0.acc[:600],
                                                                     r0.valid[:600])], pd.geometry, pd.load)
    rl = run_level.solve_run(short)
    pick = np.linspace(0, rl.chainage.size - 1, 7).astype(int)
    G = np.zeros((rl.chainage.size, pick.size))
    G[pick, np.arange(pick.size)] = 1.0
    # the selected inverse's entries (rl.sd) against solves with the factor
    np.testing.assert_allclose(np.sqrt(np.diag(rl.covariance(G))), rl.sd[pick], rtol=1e-6)


def test_the_pass_keeps_its_graded_level_in_the_map_and_the_report_lists_it(uneven_pass) -> None:
    import json

    from tsma_ros.trackmap import passdata, report
    from tsma_ros.trackmap.store import MapStore

    cfg, _, _, out, summary = uneven_pass
    store = MapStore(out.parent / "map.sqlite")
    (rec,) = store.passes("t")
    pd = passdata.PassData.from_blob(store.pass_data(rec.id))
    q = np.genfromtxt(out / "quality.csv", delimiter=",", names=True, dtype=None, encoding=None)
    assert [r["band"] for r in pd.quality] == list(np.atleast_1d(q["band"]))
    assert pd.geometry.shape[0] > 40  # the phases' level, which the map aligns passes by
    page = report.write(store, "t", cfg.track.sleeper_spacing, out.parent / "report.html")
    store.close()
    text = page.read_text()
    data = json.loads(text.split('<script id="data" type="application/json">')[1].split("</script>")[0])
    assert [r["band"] for r in data["quality"]] == [r["band"] for r in pd.quality]
    assert all(r["from"].startswith(f"pass {rec.id}") for r in data["quality"])


def test_the_runs_first_step_is_the_levels_own_least_squares(uneven_pass) -> None:
    """The response is linear in the level, so the run's undamped first step (the support and the
    run's load held) is the level's least-squares solve: it leaves the data near the noise. Started
    with the map's damping (a ridge of 1e-3 of the diagonal) it left tens of noise variances, and
    the annealed weights that followed let the load take the level's signal."""
    from tsma_ros.trackmap import passdata
    from tsma_ros.trackmap import solve as jsolve

    _, _, _, _, summary = uneven_pass
    pd = summary.pass_data
    r0 = pd.runs[0]
    short = passdata.PassData(pd.config, pd.noise_sd, [passdata.Run(r0.t0_ns, r0.dt, r0.chainage[:900], r0.acc[:900],
                                                                     r0.valid[:900])], pd.geometry, pd.load)

    def misfit(damping) -> float:
        rl = run_level.solve_run(short, max_iterations=1, damping=damping)
        return float(rl.notes[-1].split("misfit ")[1].split(" ")[0])

    assert misfit(run_level.RUN_DAMPING) < 4.0
    assert misfit((jsolve.LM_START, jsolve.LM_FLOOR)) > 10.0


def test_two_defects_the_sigma_cannot_order_are_both_named() -> None:
    """The largest isolated defect is given with the runner-up's place where their difference is
    within 2 sigma of it: which is larger, the data do not tell."""
    c = np.arange(0.0, 200.0, 0.25)

    def bumps(a2: float) -> np.ndarray:
        return 1e-3 * np.exp(-(((c - 60.0) / 2.0) ** 2)) - a2 * np.exp(-(((c - 130.0) / 2.0) ** 2))

    s = 1e-4  # white noise on every point
    cov = lambda G: s**2 * (G.T @ G)  # noqa: E731
    tie = quality.grade(c, bumps(0.98e-3), cov, 200.0, ("D1",))[0]
    assert "not told from the one at 130.00 m" in tie.note
    clear = quality.grade(c, bumps(0.5e-3), cov, 200.0, ("D1",))[0]
    assert "not told" not in clear.note and clear.peak_at_m == pytest.approx(60.0, abs=0.3)
