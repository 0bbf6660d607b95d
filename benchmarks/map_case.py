"""Study 4.11's track and passes, as the map benchmarks build them: 75 m of field-like-7 on the low
spectrum x0.5 (converged two-layer truth), 2e-3 m/s^2 noise, loads -8 to +30 % not given, odometry
up to 1.3 m and 0.2 % off. Epoch 1 is six passes; LATER are three passes over the unchanged track
(new seeds, loads and speeds), then three after a new 35 % loss over 3 sleepers."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from tsma_ros import evaluation, profiles, synthetic
from tsma_ros.config import make_config

DAY = 86_400 * 10**9
# passes after epoch 1: (load, speed km/h, seed, day, lost)
LATER = [(0.18, 112.0, 301, 40, False), (-0.04, 128.0, 302, 41, False), (0.27, 106.0, 303, 42, False),
         (0.10, 120.0, 304, 50, True), (-0.06, 134.0, 305, 51, True), (0.22, 102.0, 306, 52, True)]


@dataclasses.dataclass
class Case:
    work: Path
    prof: object  # the track before the loss
    prof2: object  # ... and after it
    c_loss: float  # the loss's middle sleeper (truth's chainage)
    first: list[Path]  # epoch 1's bags
    later: list[Path]  # LATER's bags
    odometry: list[tuple[float, float]]  # LATER's (offset m, scale): truth = reported * scale + offset
    epoch1_offsets: np.ndarray


def build(work: Path, track_seed: int = 7) -> Case:
    """Study 4.11's case (``track_seed`` 7), or the same on another field-like profile."""
    work.mkdir(parents=True, exist_ok=True)
    base = make_config()
    prof = profiles.field_like(base.track, length_m=75.0, seed=track_seed)
    level = evaluation.irr_generate(prof)
    rng = np.random.default_rng(5)  # study 4.11's odometry
    offs, scales = rng.uniform(-1.3, 1.3, 9), 1.0 + rng.uniform(-0.002, 0.002, 9)
    rng2 = np.random.default_rng(11)
    offs2, scales2 = rng2.uniform(-1.3, 1.3, len(LATER)), 1.0 + rng2.uniform(-0.002, 0.002, len(LATER))
    c_loss = float(prof.chainage[int(0.6 * prof.n_sleepers)])
    k2 = prof.stiffness.copy()
    k2[np.abs(prof.chainage - c_loss) <= 1.01 * prof.sleeper_spacing] *= 0.65
    prof2 = dataclasses.replace(prof, stiffness=k2)

    def bag(name, p, load, speed, seed, day, off, sc):
        out = work / name
        if not out.exists():
            cfg = base.replace(vehicle={"mc": base.vehicle.mc * (1.0 + load)})
            d = synthetic.simulate_drive(p, cfg, speed, 0.0, seed, irregularity=level, noise_abs=2e-3)
            synthetic.write_bag(d, p, out, base.integrator.dt, t0_ns=int(synthetic.T0_NS + day * DAY),
                                odometry=(float(off), float(sc)))
        return out

    first = [bag(f"e1-{i}", prof, evaluation.JOINT_LOADS[i], evaluation.JOINT_SPEEDS[i], 100 + i, i, offs[i],
                 scales[i]) for i in range(6)]
    later = [bag(f"later-{j}", prof2 if lost else prof, ld, sp, seed, day, offs2[j], scales2[j])
             for j, (ld, sp, seed, day, lost) in enumerate(LATER)]
    return Case(work, prof, prof2, c_loss, first, later, [(float(o), float(s)) for o, s in zip(offs2, scales2,
                                                                                              strict=True)],
                offs[:6])
