"""Track stiffness profiles: the paper's idealised case, a seeded field-like generator, CSV input.

A profile is stiffness per sleeper (N/m, both rails) at uniformly spaced sleepers.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import Track

MIN_SLEEPERS = 31


class ProfileError(ValueError):
    """A profile name or file a user gave cannot be used."""


@dataclass
class Feature:
    kind: str  # soft_spot, hanging_sleeper, transition, variation
    chainage_m: float
    size: float  # relative change at its extreme (e.g. -0.7 for a sleeper at 30 %)


@dataclass
class Profile:
    name: str
    stiffness: np.ndarray  # N/m per sleeper
    sleeper_spacing: float
    sleeper_offset: float = 0.0
    features: list[Feature] = field(default_factory=list)

    @property
    def n_sleepers(self) -> int:
        return int(self.stiffness.size)

    @property
    def chainage(self) -> np.ndarray:
        return self.sleeper_offset + self.sleeper_spacing * np.arange(self.n_sleepers)


def gaussian_bump(i: np.ndarray, centre: float, width: float, scale: float) -> np.ndarray:
    """C * phi(i; A, B): the paper's template shape in sleeper units."""
    return scale * np.exp(-0.5 * ((i - centre) / width) ** 2) / (width * np.sqrt(2 * np.pi))


def idealised_140m(track: Track, base: float = 60.0e6) -> Profile:
    """Section 4.1: three Gaussian-shaped variations along 140 m of otherwise uniform track.

    The paper does not tabulate them; ours are a soft zone (-40 %), a stiff zone (+30 %) and a
    sharp soft spot (-50 %), each a normal-pdf shape in sleeper units, ~37 m apart.
    """
    n = int(np.floor(140.0 / track.sleeper_spacing)) + 1
    i = np.arange(n, dtype=float)
    k = np.full(n, base)
    feats = []
    for centre, width, rel in ((60, 3.0, -0.40), (129, 5.0, 0.30), (198, 2.0, -0.50)):
        k += gaussian_bump(i, centre, width, rel * base * width * np.sqrt(2 * np.pi))
        kind = "soft_spot" if rel < 0 else "stiff_zone"
        feats.append(Feature(kind, track.chainage(centre), rel))
    return Profile("idealised-140m", k, track.sleeper_spacing, track.sleeper_offset, feats)


def field_like(track: Track, length_m: float = 350.0, seed: int = 0, mean: float = 60.0e6) -> Profile:
    """A seeded field-like profile.

    Statistics (per realisation):
    - background: mean ``mean``; a smooth random variation, the sum of 16 sinusoids with
      log-uniform wavelengths of 3-40 m, scaled to a 4 % standard deviation (peaks of about
      +/-8 %);
    - soft spots: Gaussian dips of 20-40 % with a 1-2.5 m standard deviation, one per ~60 m;
    - hanging sleepers: a single sleeper at 20-30 % of its local stiffness, one per ~80 m;
    - transition zones: a stiffening of +30-50 % reached over 2-5 m, held for 5-15 m and
      released over 2-5 m (a bridge or slab approach), one per ~200 m, at least one if the
      profile is longer than 150 m.
    Features are placed at least 20 m from the ends and 12 m from each other.
    """
    rng = np.random.default_rng(seed)
    Ls = track.sleeper_spacing
    n = int(np.floor(length_m / Ls)) + 1
    x = np.arange(n) * Ls
    wav = np.exp(rng.uniform(np.log(3.0), np.log(40.0), 16))
    ph = rng.uniform(0, 2 * np.pi, 16)
    amp = rng.uniform(0.5, 1.0, 16)
    bg = np.sum(amp[:, None] * np.sin(2 * np.pi * x[None, :] / wav[:, None] + ph[:, None]), axis=0)
    bg = 0.04 * (bg - bg.mean()) / bg.std()
    rel = 1.0 + bg
    feats: list[Feature] = []
    taken: list[float] = []

    def place() -> float | None:
        for _ in range(200):
            c = rng.uniform(20.0, length_m - 20.0)
            if all(abs(c - t) > 12.0 for t in taken):
                taken.append(c)
                return c
        return None

    n_trans = max(1 if length_m > 150 else 0, rng.poisson(length_m / 200.0))
    for _ in range(n_trans):
        c = place()
        if c is None:
            continue
        rise = rng.uniform(0.30, 0.50)
        ramp = rng.uniform(2.0, 5.0)
        hold = rng.uniform(5.0, 15.0)
        up = np.clip((x - (c - hold / 2 - ramp)) / ramp, 0, 1)
        down = np.clip(((c + hold / 2 + ramp) - x) / ramp, 0, 1)
        shape = np.minimum(up, down)
        shape = shape * shape * (3 - 2 * shape)  # smoothstep: no kink at the ends of the ramps
        rel *= 1.0 + rise * shape
        feats.append(Feature("transition", float(c + track.sleeper_offset), rise))
    for _ in range(max(1, rng.poisson(length_m / 60.0))):
        c = place()
        if c is None:
            continue
        depth = rng.uniform(0.20, 0.40)
        w = rng.uniform(1.0, 2.5)
        rel *= 1.0 - depth * np.exp(-0.5 * ((x - c) / w) ** 2)
        feats.append(Feature("soft_spot", float(c + track.sleeper_offset), -depth))
    for _ in range(max(1, rng.poisson(length_m / 80.0))):
        c = place()
        if c is None:
            continue
        s = int(round(c / Ls))
        frac = rng.uniform(0.20, 0.30)
        rel[s] *= frac
        feats.append(Feature("hanging_sleeper", float(s * Ls + track.sleeper_offset), frac - 1.0))
    feats.sort(key=lambda f: f.chainage_m)
    return Profile(f"field-like-{seed}", mean * rel, Ls, track.sleeper_offset, feats)


def read_csv(path: str | Path) -> Profile:
    """Read ``chainage_m,stiffness_n_per_m``, one row per sleeper, uniformly spaced."""
    p = Path(path)
    if not p.is_file():
        raise ProfileError(f"profile file not found: {p}")
    with p.open(newline="") as fh:
        reader = csv.DictReader(fh)
        cols = reader.fieldnames or []
        missing = [c for c in ("chainage_m", "stiffness_n_per_m") if c not in cols]
        if missing:
            raise ProfileError(f"{p}: missing column(s) {', '.join(missing)} (found: {', '.join(cols) or 'none'})")
        ch, k = [], []
        for row_no, row in enumerate(reader, start=2):
            try:
                ch.append(float(row["chainage_m"]))
                k.append(float(row["stiffness_n_per_m"]))
            except (TypeError, ValueError):
                raise ProfileError(f"{p}:{row_no}: not a number") from None
    ch_a, k_a = np.array(ch), np.array(k)
    if ch_a.size < MIN_SLEEPERS:
        raise ProfileError(f"{p}: {ch_a.size} sleepers, at least {MIN_SLEEPERS} are needed")
    if not (np.all(np.isfinite(ch_a)) and np.all(np.isfinite(k_a))):
        bad = int(np.flatnonzero(~(np.isfinite(ch_a) & np.isfinite(k_a)))[0]) + 2
        raise ProfileError(f"{p}:{bad}: NaN or infinite value")
    if np.any(k_a <= 0):
        bad = int(np.flatnonzero(k_a <= 0)[0]) + 2
        raise ProfileError(f"{p}:{bad}: stiffness must be > 0, got {k_a[bad - 2]:g}")
    d = np.diff(ch_a)
    spacing = float(np.median(d))
    if spacing <= 0 or np.max(np.abs(d - spacing)) > 1e-6 * max(1.0, abs(spacing)) + 1e-9:
        bad = int(np.argmax(np.abs(d - spacing))) + 3
        raise ProfileError(f"{p}:{bad}: sleeper spacing is not uniform (median {spacing:.6g} m)")
    return Profile(p.stem, k_a, spacing, float(ch_a[0]))


def write_csv(profile: Profile, path: str | Path) -> None:
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["chainage_m", "stiffness_n_per_m"])
        for c, k in zip(profile.chainage, profile.stiffness, strict=True):
            w.writerow([f"{c:.6f}", f"{k:.6g}"])


BUILTIN = ("idealised-140m", "field-like")


def resolve(name_or_csv: str, track: Track, seed: int = 0, length_m: float = 350.0) -> Profile:
    """A built-in profile by name (``field-like`` or ``field-like-<seed>``) or a CSV path."""
    if name_or_csv == "idealised-140m":
        return idealised_140m(track)
    if name_or_csv == "field-like":
        return field_like(track, length_m=length_m, seed=seed)
    if name_or_csv.startswith("field-like-") and name_or_csv[11:].isdigit():
        return field_like(track, length_m=length_m, seed=int(name_or_csv[11:]))
    if name_or_csv.lower().endswith(".csv") or Path(name_or_csv).exists():
        return read_csv(name_or_csv)
    raise ProfileError(f"unknown profile '{name_or_csv}' (built-in: {', '.join(BUILTIN)}, or a CSV file)")
