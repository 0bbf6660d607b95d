"""Which forward model: bogie acceleration of candidate inference models against the converged
reference, and their cost, measured in one process.

For each evaluation profile and speed it prints the relative RMS difference (at the 1 kHz samples,
past the first 0.1 s) of each candidate from the reference fidelity of `tsma simulate` (4 elements
per bay, Newmark at 0.1 ms), the reference's own distance from a mesh and step twice as fine, and
each candidate's cost per candidate per 45-sleeper phase at 120 km/h, amortised over a batch of 100.
docs/method.md ("The converged model") quotes this output.
Run: .venv/bin/python benchmarks/bench_model.py [--speeds 120,160,80]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tsma_ros import profiles, synthetic
from tsma_ros.config import make_config
from tsma_ros.model import simulation

# (label, elements per bay, load-point flexibility, scheme, substeps)
CANDIDATES = [
    ("paper: 1 el, plain Hermite, Wilson 1 ms", 1, False, "wilson", 1),
    ("1 el + load-point flex., Wilson 1 ms", 1, True, "wilson", 1),
    ("1 el + flex., Newmark 1 ms", 1, True, "newmark", 1),
    ("1 el + flex., Newmark 0.5 ms", 1, True, "newmark", 2),
    ("2 el, plain Hermite, Newmark 1 ms", 2, False, "newmark", 1),
    ("2 el + flex., Wilson 1 ms", 2, True, "wilson", 1),
    ("2 el + flex., Wilson 0.5 ms", 2, True, "wilson", 2),
    ("2 el + flex., Newmark 1 ms", 2, True, "newmark", 1),
    ("2 el + flex., Newmark 0.5 ms", 2, True, "newmark", 2),
    ("2 el + flex., Newmark 0.25 ms", 2, True, "newmark", 4),
]


def _acc(k, x0, v, T, m, flex, scheme, sub, oversample=1):
    cfg = make_config({"track": {"elements_per_bay": m, "load_point_flexibility": flex},
                       "integrator": {"scheme": scheme, "substeps": sub, "dt": 1e-3 / oversample}})
    x = simulation.constant_speed_positions(x0, v, T * oversample, 1e-3 / oversample)
    return simulation.simulate(k, x, cfg).bogie_acc[oversample - 1 :: oversample]


def _rel(a, ref):
    s = slice(100, None)
    return 100 * np.sqrt(np.mean((a[s] - ref[s]) ** 2) / np.mean(ref[s] ** 2))


def _ripple_amplitude(acc: np.ndarray, v: float, Ls: float) -> float:
    """Amplitude of the sleeper-passing harmonic (speed / spacing) over the steady part."""
    a = acc[200:]
    t = 1e-3 * np.arange(a.size)
    a = a[: int(a.size * v * 1e-3 / Ls) * int(round(Ls / (v * 1e-3))) or a.size]
    t = t[: a.size]
    return float(2.0 * np.abs(np.mean((a - a.mean()) * np.exp(-2j * np.pi * v / Ls * t))))


def ripple(base, speeds: list[float]) -> None:
    """The sleeper-passing ripple on uniform 60 MN/m track, each candidate against the reference:
    the error that biases the stiffness level (sleepers.model_error is set from it)."""
    k = np.full(160, 60e6)
    Ls = base.track.sleeper_spacing
    print("\nsleeper-passing ripple on uniform 60 MN/m track, relative to the reference, %")
    print(f"{'candidate':42s}" + "".join(f"{s:>12g} km/h" for s in speeds))
    refs = []
    for kmh in speeds:
        v = kmh / 3.6
        x0 = 15 * Ls
        T = int(100 * Ls / (v * 1e-3))
        refs.append((v, x0, T, _ripple_amplitude(_acc(k, x0, v, T, synthetic.REFERENCE_ELEMENTS, True, "newmark", 1,
                                                      synthetic.REFERENCE_OVERSAMPLE), v, Ls)))
    for label, m, flex, scheme, sub in CANDIDATES:
        errs = [100 * (_ripple_amplitude(_acc(k, x0, v, T, m, flex, scheme, sub), v, Ls) / r - 1)
                for v, x0, T, r in refs]
        print(f"{label:42s}" + "".join(f"{e:+17.2f}" for e in errs))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--speeds", default="120,160,80")
    args = ap.parse_args()
    base = make_config()
    profs = [profiles.idealised_140m(base.track)] + [
        profiles.field_like(base.track, length_m=75.0, seed=s) for s in (7, 13, 14, 15, 16)]
    worst = {c[0]: 0.0 for c in CANDIDATES}
    for kmh in [float(s) for s in args.speeds.split(",")]:
        v = kmh / 3.6
        print(f"\n{kmh:g} km/h: relative RMS difference from the reference, %")
        print(f"{'candidate':42s}" + "".join(f"{p.name[-14:]:>15s}" for p in profs))
        refs, conv = [], []
        for p in profs:
            x0, x1 = p.chainage[15], p.chainage[-16]
            T = int((x1 - x0) / (v * 1e-3))
            ref = _acc(p.stiffness, x0, v, T, synthetic.REFERENCE_ELEMENTS, True, "newmark", 1,
                       synthetic.REFERENCE_OVERSAMPLE)
            fine = _acc(p.stiffness, x0, v, T, 2 * synthetic.REFERENCE_ELEMENTS, False, "newmark", 1,
                        2 * synthetic.REFERENCE_OVERSAMPLE)
            refs.append((p, x0, T, ref))
            conv.append(_rel(ref, fine))
        print(f"{'reference vs 8 el plain, 0.05 ms':42s}" + "".join(f"{c:15.3f}" for c in conv))
        for label, m, flex, scheme, sub in CANDIDATES:
            errs = [_rel(_acc(p.stiffness, x0, v, T, m, flex, scheme, sub), ref) for p, x0, T, ref in refs]
            worst[label] = max(worst[label], max(errs))
            print(f"{label:42s}" + "".join(f"{e:15.2f}" for e in errs))
    ripple(base, [float(s) for s in args.speeds.split(",")])
    print("\ncost per candidate per 45-sleeper phase at 120 km/h (batch of 100, all threads), and the worst "
          "difference over the profiles and speeds above")
    rng = np.random.default_rng(0)
    K = 60e6 * (1 + 0.2 * rng.standard_normal((100, 45))).clip(0.3, None)
    x = simulation.constant_speed_positions(15 * 0.545, 120 / 3.6, 359, 1e-3)
    for label, m, flex, scheme, sub in CANDIDATES:
        cfg = make_config({"track": {"elements_per_bay": m, "load_point_flexibility": flex},
                           "integrator": {"scheme": scheme, "substeps": sub}})
        simulation.simulate_batch(K[:2], x, cfg)
        t0 = time.perf_counter()
        for _ in range(3):
            simulation.simulate_batch(K, x, cfg)
        ms = (time.perf_counter() - t0) / 3 / K.shape[0] * 1e3
        print(f"{label:42s} {ms:6.3f} ms   worst {worst[label]:6.2f} %")


if __name__ == "__main__":
    main()
