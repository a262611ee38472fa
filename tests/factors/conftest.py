import sys
from pathlib import Path

import numpy as np
import pytest

# Plain `pytest` from a checkout that is not pip-installed does not see the repo
# root; CI installs with `pip install -e .` and this is then a no-op.
_ROOT = str(Path(__file__).resolve().parents[2])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
