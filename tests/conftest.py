import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MPLBACKEND", "Agg")

REPO = Path(__file__).resolve().parents[1]
#: the real recordings: ../shared/real-data next to the repository, or $DUALGRASP_REAL_DATA (e.g. from a worktree)
REAL_DATA = Path(os.environ.get("DUALGRASP_REAL_DATA") or REPO.parent / "shared" / "real-data")


@pytest.fixture
def real_data() -> Path:
    if not REAL_DATA.is_dir():
        pytest.skip(f"real recordings not found at {REAL_DATA} (the shared/real-data folder is absent)")
    return REAL_DATA


def tiny_recording(T=50, seed=0, with_fsr=True, truth=False):
    """A small valid Recording built by hand (no simulator)."""
    from dualgrasp_fg import Recording

    rng = np.random.default_rng(seed)
    t = np.arange(T) / 100.0
    base = np.array([0.3, 0.0, 1.0])
    diodes = base + 0.05 * rng.standard_normal((T, 2, 9, 3))
    diodes[rng.random((T, 2, 9)) < 0.1] = np.nan
    fsr = rng.random((T, 2, 5)) if with_fsr else None
    return Recording(t=t, diodes=diodes, fsr=fsr, meta={"source": "tiny", "generator": "tests"})
