import os
import sys
from pathlib import Path

# Taichi's kernel cache in a throw-away place; reference_ode importable as a plain module.
os.environ.setdefault("CDPR_TI_CACHE", os.path.join(os.environ.get("TMPDIR", "/tmp"), "cdpr_ti_test_cache"))
sys.path.insert(0, str(Path(__file__).parent))
