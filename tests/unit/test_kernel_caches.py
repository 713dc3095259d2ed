"""numba's caches of the kernel modules are dropped when any kernel module's source changes
(ncsverify._kernels: numba itself checks only the compiled function's own file)."""

from __future__ import annotations

from pathlib import Path

from ncsverify._kernels import _drop_stale_caches


def _tree(root: Path) -> tuple[Path, Path]:
    (root / "__pycache__").mkdir(parents=True)
    (root / "sim" / "__pycache__").mkdir(parents=True)
    (root / "_solver_numba.py").write_text("def solve(): return 1\n")
    (root / "sim" / "_loop_numba.py").write_text("from _solver_numba import solve\n")
    caller = root / "sim" / "__pycache__" / "_loop_numba.run_loop-10.py311.1.nbc"
    index = root / "sim" / "__pycache__" / "_loop_numba.run_loop-10.py311.nbi"
    for path in (caller, index):
        path.write_bytes(b"cached")
    return caller, index


def test_a_change_in_a_callee_module_drops_the_callers_cache(tmp_path: Path) -> None:
    caller, index = _tree(tmp_path)
    assert _drop_stale_caches(tmp_path)  # no digest yet: the caches' sources are unknown
    assert not caller.exists() and not index.exists()
    caller.write_bytes(b"rebuilt")
    assert not _drop_stale_caches(tmp_path)  # same sources: the cache is kept
    assert caller.exists()
    (tmp_path / "_solver_numba.py").write_text("def solve(): return 2\n")
    assert _drop_stale_caches(tmp_path)
    assert not caller.exists()


def test_other_files_in_the_cache_folder_are_kept(tmp_path: Path) -> None:
    _tree(tmp_path)
    other = tmp_path / "sim" / "__pycache__" / "engine.cpython-311.pyc"
    other.write_bytes(b"pyc")
    _drop_stale_caches(tmp_path)
    assert other.exists()
