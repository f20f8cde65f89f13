"""The compiled core's on-disk cache across its stage files (issue 24): numba keys a cached
function on its own file only (numba issue #1833), so ``apf_envs.kernel`` caches under a
directory named for the hash of every stage's source. Edit a callee in one stage of a temporary
copy of the package, and a new process running its caller in another stage sees the change."""

import os
import pathlib
import shutil
import subprocess
import sys

import pytest

import apf_envs

PROGRAM = """
import numpy as np
from apf_envs import kernel
D, R, RHO, OUT = np.array([0.5]), np.array([0.1]), np.array([1.0]), np.empty((1, 3))
kernel.potential_batch(D, R, RHO, OUT)  # batch.py's loop over geometry.py's _potential
print(repr(float(OUT[0, 0])), kernel.CACHE_KEY, kernel.CACHE_DIR.is_dir())
"""


def _run(root, cache):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), PYTHONPATH=str(root))
    out = subprocess.run([sys.executable, "-c", PROGRAM], env=env, cwd=root, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    value, key, made = out.stdout.split()
    return float(value), key, made == "True"


def test_an_edit_in_a_callees_stage_reaches_its_cached_caller(tmp_path):
    src = pathlib.Path(apf_envs.__file__).parent
    shutil.copytree(src, tmp_path / "apf_envs", ignore=shutil.ignore_patterns("__pycache__"))
    cache = tmp_path / "cache"
    first, key, made = _run(tmp_path, cache)
    assert made and first > 0
    again, key_again, _ = _run(tmp_path, cache)  # from the cache: the same
    assert (again, key_again) == (first, key)
    geometry = tmp_path / "apf_envs" / "kernel" / "geometry.py"
    text = geometry.read_text()
    assert text.count("    return f * f, ") == 1
    geometry.write_text(text.replace("    return f * f, ", "    return 3.0 * f * f, "))  # V of eq. (7), tripled
    changed, new_key, _ = _run(tmp_path, cache)
    assert new_key != key
    assert changed == pytest.approx(3.0 * first, rel=1e-12)  # a stale cache would give `first`
    assert [p.name for p in cache.glob("apf-kernel-*")] == [f"apf-kernel-{new_key}"]  # the old one removed
