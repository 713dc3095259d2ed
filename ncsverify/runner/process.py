"""The runner's process-wide settings, opt-in: a library caller's process is left as it is.

Three things a campaign can do to the process it runs in, each only after
:func:`configure_process` (the CLI calls it; a script may):

- ``reuse_freed_memory``: raise glibc's mmap and trim thresholds in this process and keep
  numpy from advising huge pages for its large arrays (:mod:`ncsverify._malloc`), which makes
  chunks simulated here (``n_jobs=1``) faster. It cannot be undone for the life of the process.
- ``fork_workers``: start the local worker pool by forking this process (Linux), which is fast
  (the workers inherit the imported libraries) but safe only in a process that has started no
  threads of its own; otherwise the workers are spawned (a fresh interpreter each).
- ``handle_signals``: while chunks run, the first SIGINT/SIGTERM finishes and saves the chunks in
  flight before stopping (:func:`ncsverify._pool.deferred_interrupts`, handlers restored
  afterwards); otherwise SIGINT raises KeyboardInterrupt where it lands, as Python does by
  default, and the chunks already written stay (a resume completes them).

None of them changes a result: tables are bit-identical either way. The worker processes the
runner starts itself always keep freed memory (they are the runner's own processes); the
global ``multiprocessing`` start method and the environment are never changed.
"""

from __future__ import annotations

import dataclasses

from ncsverify._malloc import reuse_freed_memory as _reuse_freed_memory

__all__ = ["ProcessSettings", "configure_process", "process_settings"]


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ProcessSettings:
    """Which process-wide effects the runner may have on the calling process (module
    docstring); all off by default."""

    reuse_freed_memory: bool = False
    fork_workers: bool = False
    handle_signals: bool = False


_CURRENT = [ProcessSettings()]


def configure_process(
    *, reuse_freed_memory: bool = True, fork_workers: bool = True, handle_signals: bool = True
) -> ProcessSettings:
    """Opt this process in to the runner's process-wide effects (all by default, as the CLI
    does) and return the settings now in force. ``reuse_freed_memory`` takes effect at once and
    stays for the life of the process (``False`` later does not undo it)."""
    settings = ProcessSettings(
        reuse_freed_memory=reuse_freed_memory,
        fork_workers=fork_workers,
        handle_signals=handle_signals,
    )
    if settings.reuse_freed_memory:
        _reuse_freed_memory()
    _CURRENT[0] = settings
    return settings


def process_settings() -> ProcessSettings:
    """The settings in force (:func:`configure_process`; all off until it is called)."""
    return _CURRENT[0]
