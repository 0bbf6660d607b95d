"""One phase checked against the track map: the map's own problem, one pass's segment as a factor.

Once the map knows the rail's unloaded level and the support, one more pass is not the one-pass
problem. The phase is the joint solve's segment (trackmap/joint.py), linearised at the map's
solution: the same inference model, beam and finite-difference Jacobian (model/sensitivity.py),
with the map's level held (its error is far below what a pass tells, trackmap/bound.py), and the
unknowns

- ln k of every map sleeper the phase's data feel, with the map's ln k and sigma as the prior;
- the pass's own: its carriage load (ln of the factor on ``vehicle.mc``), its frame against the
  map (offset, scale) and the vehicle's start-state modes; the load and frame are carried from
  phase to phase as the run's posterior (one per run; a phase tells them well).

A Gauss-Newton step from the map's solution gives this pass's posterior of ln k with its own
unknowns marginalised: the map updated by one pass, which is what the node publishes, its sigma
widened by the misfit left over the noise and by the model's own error. Zones of 1-5 sleepers are
tested against the map by the map's own rule (inference/map_prior.py, trackmap/belief.zone_z), on
the step at the noise's own variance: linearised at the map it is a score test, exact at "nothing
changed", which is what an alert must reject. A zone found changed is released, the phase
linearised again where it moved, and the alert widened over the zones beside it that changed the
same way. Until a phase confirms the run's frame, a phase the map cannot explain is linearised
again for its frame and not tested.

Cost: one base run, the sleepers' columns in one batch, five runs for load, frame and the modes:
tens of milliseconds a phase (twice that over a change), where the sleepers solver's fit takes
hundreds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..config import Config
from ..io.measurements import Measurements
from ..model import sensitivity, simulation
from ..trackmap import joint
from ..trackmap.belief import MODEL_LNK_SD
from . import initial_state, metrics, rail_level
from .map_prior import FRAME_DRIFT_M, LOAD_DRIFT, SEPARATION, Alert, RunPrior

LEAD_M = joint.LEAD_M  # simulated from rest this far before the phase's first datum
LAG_M = 2.0  # a sleeper is checked once the wheels (the rearmost) are this far past it
DATA_BEFORE_M = 3.0  # and its data run from this far before it
# until a run's frame is confirmed, a phase the map leaves more misfit than this (noise variances),
# its changes released, is not tested for change: the map does not explain it (another track, a
# frame not found: 300-10,000). A phase over the map's own track leaves 1.0-1.8, and one over a new
# 35 % loss up to 23 before the release (benchmarks/bench_map_prior.py, three tracks). A phase
# that leaves at most CONFIRM_MISFIT confirms the run's frame.
MISFIT_LIMIT = 25.0
CONFIRM_MISFIT = 4.0
RELINEARISE = 2  # more linearisations of a phase, at most, while the map leaves over
RELINEARISE_MISFIT = 2.0  # ... this misfit (noise variances)
RELINEARISE_SEARCHED = 5  # ... and in a run's first phase, whose frame was searched


def history_m(cfg: Config) -> float:
    """How far behind a phase's kept sleepers its check reads the data (a live buffer keeps this)."""
    return LAG_M + sensitivity.behind_of(cfg) + DATA_BEFORE_M + LEAD_M + 1.0


@dataclass
class MapCheck:
    """A phase's check: the map sleepers it makes final (their posterior ln k and sd, their train
    chainage), its alerts, and its fit."""

    ln_k: np.ndarray
    ln_k_sd: np.ndarray
    chainage: np.ndarray  # in the train's odometry
    alerts: list[Alert] = field(default_factory=list)
    misfit: float = float("nan")  # the residual's mean square over the noise's, after the step
    fit_j: np.ndarray | None = None  # buffer indices of the fitted samples
    fit_acc: np.ndarray | None = None
    note: str = ""
    simulations: int = 0
    geometry: np.ndarray | None = None  # (rows, 3) the loaded level over its sleepers (rail_level.geometry's)


@dataclass
class _Window:
    """A phase's data on the map's beam (the joint solve's segment): what a linearisation needs."""

    cfg: Config
    xo: np.ndarray  # (T+1,) the train's chainage of the leading wheelset, from the static start
    c_ref: float  # the chainage the frame's scale is about
    origin: float  # the map chainage of the beam's first sleeper: the model frame's zero
    level: tuple[np.ndarray, np.ndarray]  # the map's level on the beam (model frame)
    params: list  # the sleepers' ln k columns (sensitivity.Local)
    target: np.ndarray  # (T,)
    w: np.ndarray  # (T,) valid / sigma over the data, 0 in the lead-in
    modes: tuple

    def linearise(self, lnk_beam: np.ndarray, at: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """(acc, e, J, simulations) at the beam's ln k and the pass's own ``at`` (load, offset,
        scale): the residual on the inference model, the Jacobian on its linearisation model, in
        the sleepers' ln k then the pass's own (load, offset, scale, start modes)."""
        cfg, level, w = self.cfg, self.level, self.w
        kb = np.exp(lnk_beam)
        load_cfg = joint._loaded(cfg, float(at[0]))
        lin_l = joint._lin(load_cfg)
        x = self.xo + float(at[1]) + float(at[2]) * (self.xo - self.c_ref) - self.origin
        acc = simulation.simulate_batch(kb[None, :], x, load_cfg, None, level)[0][0]
        st0 = simulation.static_state(kb, float(x[0]), lin_l, level)

        def start(K: np.ndarray, Y: np.ndarray | None) -> np.ndarray:
            return simulation.static_state(K, float(x[0]), lin_l, level if Y is None else (level[0], Y))

        base, J, sims = sensitivity.jacobian(kb, x, lin_l, st0, level, self.params, {"k": joint.H_LNK}, start)[:3]
        # the pass's own: load, offset, scale (finite differences, static starts), the start modes
        acc_l = simulation.simulate_batch(kb[None, :], x, joint._lin(joint._loaded(cfg, float(at[0]) + joint.H_LOAD)),
                                          None, level)[0][0]
        acc_f = [simulation.simulate_batch(kb[None, :], xx, lin_l, None, level)[0][0]
                 for xx in (x + joint.H_OFFSET, x + joint.H_SCALE * (self.xo - self.c_ref))]
        _, G = initial_state.response(
            lambda S: simulation.simulate_batch(np.repeat(kb[None, :], S.shape[0], axis=0), x, lin_l, S, level)[0],
            st0, w, self.modes)
        Jl = np.column_stack([w * (acc_l - base) / joint.H_LOAD, w * (acc_f[0] - base) / joint.H_OFFSET,
                              w * (acc_f[1] - base) / joint.H_SCALE, G])
        return acc, w * (self.target - acc), np.hstack([J.toarray() * w[:, None], Jl]), sims + 5


def _step(e: np.ndarray, J: np.ndarray, prec: np.ndarray, dev: np.ndarray, n: int, f: float | None = None
          ) -> tuple[np.ndarray, np.ndarray, float]:
    """The Gauss-Newton step from the linearisation point (``dev`` from the prior's mean, ``prec``
    the prior's precision), its covariance and the misfit factor f: the misfit the step leaves
    over the noise (the model's error, the map's level error) widens the data's variance first.
    With ``f`` given, the data's variance is the noise's times f."""
    JtJ, Jte = J.T @ J, J.T @ e
    if f is not None:
        H = JtJ / f + np.diag(prec)
        return np.linalg.solve(H, Jte / f - prec * dev), np.linalg.inv(H), f
    f = 1.0
    for _ in range(3):
        step = np.linalg.solve(JtJ / f + np.diag(prec), Jte / f - prec * dev)
        r1 = e - J @ step
        f_new = max(float(r1 @ r1) / max(n, 1), 1.0)
        if abs(f_new - f) < 0.05 * f:
            break
        f = f_new
    H = JtJ / f + np.diag(prec)
    return np.linalg.solve(H, Jte / f - prec * dev), np.linalg.inv(H), f


def _test(rp: RunPrior, cols: np.ndarray, lnk_at: np.ndarray, e: np.ndarray, J: np.ndarray, prec: np.ndarray,
          dev: np.ndarray, n: int, n_k: int, final: np.ndarray) -> list[Alert]:
    """The zones ending at ``final`` tested against the map, from the step at the noise's own
    variance: the misfit a change leaves would otherwise widen the data's variance and hide it (a
    35 % loss left 15-23 noise variances in its phases and went untested). The model's error is
    in the test's sd (belief.MODEL_LNK_SD), and a change must be ALERT_CHANGE at least."""
    step, C, _ = _step(e, J, prec, dev, n, f=1.0)
    return rp.test(cols, lnk_at + step[:n_k], C[:n_k, :n_k], final)


def _widen(rp: RunPrior, alerts: list[Alert], cols: np.ndarray, lnk_at: np.ndarray, released: np.ndarray,
           e: np.ndarray, J: np.ndarray, prec: np.ndarray, dev: np.ndarray, n: int, n_k: int) -> bool:
    """The zones beside an alert, given its release (none holding a released sleeper), that the
    map's rule finds changed the same way: each widens that alert. Whether any did."""
    step, C, _ = _step(e, J, prec, dev, n, f=1.0)
    grown = False
    for _, i, wdt, dm, _ in sorted(rp.candidates(cols, lnk_at + step[:n_k], C[:n_k, :n_k], np.ones(cols.size, bool)),
                                   reverse=True):
        if released[i : i + wdt].any():
            continue
        lo, hi = int(cols[i]), int(cols[i]) + wdt
        for a in alerts:
            a_lo, a_hi = a.zone
            if lo < a_hi + SEPARATION and hi > a_lo - SEPARATION and (dm < 0) == (a.change < 0):
                rp.widen(a, lo, hi)
                released[i : i + wdt] = True
                grown = True
                break
    return grown


def check(rp: RunPrior, meas: Measurements, c_from: float, c_to: float, j_end: int,
          cfg: Config) -> MapCheck:
    """The map sleepers whose train chainage is in [c_from - LAG_M, c_to - LAG_M) checked against
    the map, from the buffer's samples up to ``j_end`` (exclusive, buffer indices)."""
    run = rp.own
    behind = sensitivity.behind_of(cfg)
    lag = LAG_M + behind
    c = meas.chainage
    j_a = int(np.searchsorted(c, c_from - lag - DATA_BEFORE_M))
    j0 = max(int(np.searchsorted(c, c[j_a] - LEAD_M)), 0)
    j_a = max(j_a, j0 + 1)
    note = ""
    searched = rp.offset is None
    if searched:  # the run's first phase: the frame found by search
        rp.c_ref, rp.scale = float(c[j_a]), 0.0
        rp.offset = rp.search(c[j0:j_end], meas.acc[j0 + 1 : j_end], meas.valid[j0 + 1 : j_end], j_a - j0, cfg)
        note = f"frame searched: {rp.offset:+.3f} m; "
    pr = rp.prior
    sc, Ls = pr.sleeper_chainage_m, pr.sleeper_spacing_m
    xo = c[j0:j_end]
    xm = rp.to_map(xo)
    # the beam: the map's sleepers (its edge value beyond it) from behind the rearmost wheelset to
    # ahead of the leading one, as a joint solve's segment
    i_b0 = int(math.floor((xm[0] - behind - sc[0]) / Ls)) - joint.BEHIND_SLEEPERS
    i_b1 = int(math.ceil((xm[-1] - sc[0]) / Ls)) + joint.AHEAD_SLEEPERS
    ib = np.arange(i_b0, i_b1 + 1)
    inside = (ib >= 0) & (ib < sc.size)
    lnk = pr.ln_k[np.clip(ib, 0, sc.size - 1)]
    origin = sc[0] + i_b0 * Ls
    lc = pr.level_chainage_m
    on = (lc >= origin - 1.0) & (lc <= origin + ib.size * Ls + 1.0)
    x = xm - origin
    lin_l = joint._lin(joint._loaded(cfg, run.load))
    target = meas.acc[j0 + 1 : j_end]
    data = meas.valid[j0 + 1 : j_end].astype(bool)
    data[: j_a - j0 - 1] = False  # the lead-in: simulated, not fitted
    sigma2 = metrics.noise_variance(target[data], cfg.integrator.dt, taper=True)
    sigma2 = max(sigma2, 1e-8 * float(np.mean(target[data] ** 2)))
    params, cols, beam_of = [], [], []
    for i in np.flatnonzero(inside):
        p = sensitivity.sleeper_local((int(i),), lin_l)
        if p.first > x[-1] or p.last + behind < x[0]:
            continue
        params.append(p)
        cols.append(int(ib[i]))
        beam_of.append(int(i))
    win = _Window(cfg, xo, rp.c_ref, origin, (lc[on] - origin, pr.level_m[on]), params, target,
                  data / math.sqrt(sigma2), joint.modes_of(lin_l))
    cols_a, beam, n_k = np.array(cols), np.array(beam_of), len(cols)
    n = int(np.count_nonzero(data))
    sims = 0

    sd_k = rp.inflation * pr.ln_k_std[cols_a]
    prec = np.concatenate([1.0 / sd_k**2,
                           [1.0 / (run.load_sd**2 + LOAD_DRIFT**2), 1.0 / (run.offset_sd**2 + FRAME_DRIFT_M**2),
                            1.0 / run.scale_sd**2], 1.0 / joint.modes_prior(lin_l) ** 2])

    # the pass's own unknowns where the run left them (their prior), and where this phase is
    # linearised (``at``: moved below while the map leaves much misfit)
    own0 = np.array([run.load, rp.offset, rp.scale])
    at, dev = own0.copy(), np.zeros(prec.size)
    # a zone this run found changed stays released where it was read (its later phases would
    # otherwise see the change again as misfit the map's prior will not let go of)
    held = np.array([rp.released.get(int(i), np.nan) for i in cols_a])
    kept = np.isfinite(held)
    if kept.any():
        lnk = lnk.copy()
        lnk[beam[kept]] = held[kept]
        prec[:n_k][kept] = 1.0 / joint.LNK_PRIOR**2
        dev[:n_k][kept] = held[kept] - pr.ln_k[cols_a][kept]
    acc, e, Jall, s_l = win.linearise(lnk, at)
    sims += s_l
    step, C, f = _step(e, Jall, prec, dev, n)
    # the sleepers this phase makes final, in the train's chainage, and the zones ending there
    # tested against the map (at the map's solution: a score test at "nothing changed")
    c_train = rp.from_map(sc[cols_a])
    final = (c_train >= c_from - lag) & (c_train < c_to - lag)
    # tested where the map explains the phase well enough; linearised again for the pass's own
    # (the frame, the load) while it leaves much misfit, until a phase has confirmed the frame
    # (then a misfit is a change's, which the release takes up): the run's first phase, whose
    # searched frame may be a decimetre off (12 cm left 594 noise variances), gets more tries
    alerts: list[Alert] = []
    tries = RELINEARISE_SEARCHED if searched else 0 if run.confirmed else RELINEARISE
    for it in range(tries + 1):
        if run.confirmed or f <= MISFIT_LIMIT:
            alerts = _test(rp, cols_a, pr.ln_k[cols_a] + dev[:n_k], e, Jall, prec, dev, n, n_k, cols_a[final])
        if alerts or f <= RELINEARISE_MISFIT or it == tries:
            break
        at = at + step[n_k : n_k + 3]
        dev[n_k : n_k + 3] = at - own0
        acc, e, Jall, s_l = win.linearise(lnk, at)
        sims += s_l
        step, C, f = _step(e, Jall, prec, dev, n)
    mean = pr.ln_k[cols_a] + dev[:n_k] + step[:n_k]
    if alerts:
        # a zone found changed is released to the prior of a track not yet seen (as the map's
        # belief releases it) and the phase linearised again where it moved to: its change is the
        # data's, not the map's pulled a little. The zones beside it are then tested given it: the
        # rest of the change (a loss over three sleepers was first alerted on one or two of them)
        # widens its alert, and is released in turn
        map_k = pr.ln_k[cols_a]

        def released() -> np.ndarray:
            out = np.zeros(n_k, bool)
            for a in alerts:
                lo, hi = a.zone
                out |= (cols_a >= lo) & (cols_a < hi)
            return out

        rel = released()
        dev[:n_k][rel] = mean[rel] - map_k[rel]  # linearised where the released sleepers moved to
        lnk2 = lnk.copy()
        lnk2[beam[rel]] = map_k[rel] + dev[:n_k][rel]
        prec2 = prec.copy()
        prec2[:n_k][rel] = 1.0 / joint.LNK_PRIOR**2
        acc, e, Jall, s_l = win.linearise(lnk2, at)
        sims += s_l
        step, C, f = _step(e, Jall, prec2, dev, n)
        if _widen(rp, alerts, cols_a, map_k + dev[:n_k], rel.copy(), e, Jall, prec2, dev, n, n_k):
            # the zones it grew over, released on the same linearisation (they were linearised at
            # the map's values). Linearised again where they moved, the passes over study 4.11's
            # loss read 0.84-0.92x the map's error instead of 0.89-1.37x, but the phase took three
            # linearisations, 0.31 s live against its 0.245 s at 120 km/h: the train's time decides
            rel = released()
            prec2[:n_k][rel] = 1.0 / joint.LNK_PRIOR**2
            step, C, f = _step(e, Jall, prec2, dev, n)
        mean = map_k + dev[:n_k] + step[:n_k]
        for a in alerts:
            lo, hi = a.zone
            z = (cols_a >= lo) & (cols_a < hi)
            a.change = math.expm1(float(np.mean(mean[z] - map_k[z])))
        kept |= rel
    if f > MISFIT_LIMIT and not run.confirmed:
        # before the run has shown its frame in the map, what the map cannot explain even with the
        # changes released is not tested
        rp.forget(alerts)
        alerts, kept = [], kept & np.isfinite(held)  # nor held as changed
        note += (f"the map does not explain this phase ({f:.0f} noise variances of misfit: another track, "
                 "or a frame not found): no change tested; ")
    for i in np.flatnonzero(kept):
        rp.released[int(cols_a[i])] = float(mean[i])
    # the run's own unknowns carried to the next phase; a phase the map explains confirms the
    # run's frame, and from then on a misfit is the track's change or the model's error, not the
    # map's failing (a new loss left up to 23 noise variances before its release)
    run.confirmed = run.confirmed or f <= CONFIRM_MISFIT
    own = at + step[n_k : n_k + 3]
    run.load, run.load_sd = float(own[0]), math.sqrt(C[n_k, n_k])
    rp.offset, run.offset_sd = float(own[1]), math.sqrt(C[n_k + 1, n_k + 1])
    rp.scale, run.scale_sd = float(own[2]), math.sqrt(C[n_k + 2, n_k + 2])
    # the published sigma: the posterior's and the model's own error, which one pass does not
    # average away (it is the map's too: the data that agree with the map agree with its bias)
    sd = np.sqrt(np.diag(C)[:n_k] + MODEL_LNK_SD**2)
    fit = acc.copy()
    fit[data] += (Jall @ step)[data] / win.w[data]
    # the loaded level over the sleepers made final: the map's unloaded level where the frame puts
    # the wheel, plus the static deflection on this pass's support under its load
    k_post = lnk.copy()
    k_post[beam] = mean
    step_m = rail_level.GEOMETRY_STEP_M
    chain = np.arange(math.ceil((c_from - lag) / step_m - 1e-9), math.ceil((c_to - lag) / step_m - 1e-9)) * step_m
    at_map = rp.to_map(chain)
    level_u = np.interp(at_map, lc, pr.level_m)
    defl = rail_level.static_deflection(np.exp(k_post), at_map - origin, joint._loaded(cfg, run.load))
    geometry = np.column_stack([chain, level_u + defl, np.interp(at_map, lc, pr.level_std_m)])
    note += (f"map check: load {100 * math.expm1(run.load):+.1f} +- {100 * run.load_sd:.1f} %, frame "
             f"{rp.offset:+.3f} m, scale {1e3 * rp.scale:+.2f} per mille, misfit {f:.2f} noise variances")
    return MapCheck(mean[final], sd[final], c_train[final], alerts, f,
                    np.arange(j0 + 1, j_end), fit, note, sims, geometry)
