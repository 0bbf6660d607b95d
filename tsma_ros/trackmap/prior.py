"""The map as a train's prior: what a train needs of a track to check one pass against it.

``tsma map export DB --track-id T --prior --out FILE`` writes, from the track's latest joint
solution (trackmap/solve.py), each sleeper's ln k with its sigma, the rail's unloaded level at
the solve's own nodes with its sigma, and the solution's time, optionally for a window of the
track. The node (``map_prior``) and ``tsma replay --map-prior`` read it (inference/map_prior.py).

The file is a NumPy ``.npz`` (no pickles): arrays of the same names as below and the scalar
fields. A train's computer reads it with NumPy alone, and a newer schema is refused by name.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .store import MapStore

PRIOR_SCHEMA = 1
PRIOR_KIND = "tsma_ros map prior"


class PriorError(ValueError):
    """A prior file that cannot be used (another schema, another track, no overlap): one line."""


@dataclass
class MapPrior:
    track_id: str
    solution_id: int
    solution_utc: str  # the latest pass the solution holds (ISO 8601 UTC): the belief's time
    passes: int  # how many passes it holds
    sleeper_chainage_m: np.ndarray  # (n,) the map's sleepers, in the map's frame
    ln_k: np.ndarray  # (n,) ln of the support stiffness, N/m
    ln_k_std: np.ndarray  # (n,)
    level_chainage_m: np.ndarray  # (m,) the level's nodes
    level_m: np.ndarray  # (m,) the rail's unloaded level, m positive down
    level_std_m: np.ndarray  # (m,)
    sleeper_spacing_m: float

    @property
    def span(self) -> tuple[float, float]:
        """The chainage the prior's sleepers cover (m)."""
        return float(self.sleeper_chainage_m[0]), float(self.sleeper_chainage_m[-1])

    def window(self, start_m: float | None, end_m: float | None) -> MapPrior:
        lo = -math.inf if start_m is None else start_m
        hi = math.inf if end_m is None else end_m
        s = (self.sleeper_chainage_m >= lo) & (self.sleeper_chainage_m <= hi)
        # the level a little beyond: the bogie feels it before the first sleeper (LEVEL_MARGIN_M)
        g = (self.level_chainage_m >= lo - 6.0) & (self.level_chainage_m <= hi + 6.0)
        return MapPrior(self.track_id, self.solution_id, self.solution_utc, self.passes,
                        self.sleeper_chainage_m[s], self.ln_k[s], self.ln_k_std[s], self.level_chainage_m[g],
                        self.level_m[g], self.level_std_m[g], self.sleeper_spacing_m)

    def save(self, path: str | Path) -> None:
        """Written atomically (a temporary file beside it, fsync, rename): a train never reads half."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"kind": PRIOR_KIND, "schema": PRIOR_SCHEMA, "track_id": self.track_id,
                "solution_id": self.solution_id, "solution_utc": self.solution_utc, "passes": self.passes,
                "sleeper_spacing_m": self.sleeper_spacing_m}
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(f, meta=np.array(json.dumps(meta)), sleeper_chainage_m=self.sleeper_chainage_m,
                         ln_k=self.ln_k, ln_k_std=self.ln_k_std, level_chainage_m=self.level_chainage_m,
                         level_m=self.level_m, level_std_m=self.level_std_m)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


ARRAYS = ("sleeper_chainage_m", "ln_k", "ln_k_std", "level_chainage_m", "level_m", "level_std_m")


def load(path: str | Path) -> MapPrior:
    """The prior in ``path``; PriorError with the reason if it is not one this software reads."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            arrays = {name: np.asarray(z[name], dtype=float) for name in ARRAYS}
    except FileNotFoundError:
        raise PriorError(f"map prior '{path}' does not exist") from None
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        raise PriorError(f"map prior '{path}' is not a tsma_ros map prior ({exc.__class__.__name__}: {exc})") from None
    if meta.get("kind") != PRIOR_KIND:
        raise PriorError(f"map prior '{path}' is not a tsma_ros map prior")
    if int(meta.get("schema", -1)) != PRIOR_SCHEMA:
        raise PriorError(f"map prior '{path}' has schema {meta.get('schema')}, this tsma_ros reads {PRIOR_SCHEMA}")
    n, m = arrays["ln_k"].size, arrays["level_m"].size
    if n < 2 or any(arrays[a].size != n for a in ARRAYS[:3]) or any(arrays[a].size != m for a in ARRAYS[3:]):
        raise PriorError(f"map prior '{path}' has inconsistent arrays")
    if not (np.all(np.isfinite(arrays["ln_k"])) and np.all(arrays["ln_k_std"] > 0)
            and np.all(np.diff(arrays["sleeper_chainage_m"]) > 0) and np.all(np.diff(arrays["level_chainage_m"]) > 0)):
        raise PriorError(f"map prior '{path}' has non-finite values or unordered chainage")
    return MapPrior(str(meta["track_id"]), int(meta["solution_id"]), str(meta["solution_utc"]), int(meta["passes"]),
                    sleeper_spacing_m=float(meta["sleeper_spacing_m"]), **arrays)


def export(store: MapStore, track_id: str, spacing: float, start_m: float | None = None,
           end_m: float | None = None) -> MapPrior:
    """The track's latest joint solution as a prior; PriorError if there is none a train can use."""
    from .service import latest_solution

    sol = latest_solution(store, track_id)
    if sol is None:
        raise PriorError(f"track '{track_id}' has no joint solution yet: run tsma map solve first")
    rows = store.solution_rows(int(sol["id"]))
    level = store.solution_level(int(sol["id"]))
    if level.shape[0] < 2:
        raise PriorError(f"solution {sol['id']} of '{track_id}' was stored without its level at its nodes "
                         "(before schema 4): run tsma map solve again")
    prior = MapPrior(track_id, int(sol["id"]), str(sol["last_pass_utc"]), int(sol["passes"]), rows[:, 0],
                     np.log(rows[:, 1]), rows[:, 2] / rows[:, 1], level[:, 0], level[:, 1], level[:, 2], spacing)
    prior = prior.window(start_m, end_m)
    if prior.ln_k.size < 2:
        raise PriorError(f"the window {start_m}..{end_m} m holds fewer than 2 of the solution's sleepers "
                         f"({rows[0, 0]:.1f}..{rows[-1, 0]:.1f} m)")
    return prior
