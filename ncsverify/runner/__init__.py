"""Running campaigns: expanded runs -> batched simulations -> checked rows, in parallel.

Data flows one way through the package's modules (docs/develop.md "Layer order"):

- :mod:`~ncsverify.runner.build`: one run's objects from its plain :class:`RunSpec` (plant,
  controller design, delays, reference profile; cached), and the keys that group runs;
- :mod:`~ncsverify.runner.batch`: compatible runs simulated in lockstep, checked against the
  invariants and reduced to one results row each;
- :mod:`~ncsverify.runner.backends`: chunks of runs on local worker processes or a dask cluster;
- :mod:`~ncsverify.runner.folder`: the results folder, and everything checked before simulating;
- :mod:`~ncsverify.runner.records`, :mod:`~ncsverify.runner.latency`: what is recorded beside
  the results (design certificates and declared τmax; the latency pass);
- :mod:`~ncsverify.runner.campaign`: the orchestration (:func:`run_campaign`);
- :mod:`~ncsverify.runner.replay`: one stored run re-simulated from its seed.

- :mod:`~ncsverify.runner.process`: the process-wide effects a caller opts in to
  (:func:`configure_process`: allocator, forked workers, signal handling); a library caller's
  process is left as it is unless it calls it.

The result table does not depend on the backend, the worker count, the chunking or the process
settings (tests prove it); only measured times (wall time, latency) vary between executions.

Everything a caller needs is importable from this package (``__all__``); the submodules'
other names are internal.
"""

from ncsverify.runner.backends import (
    BACKENDS,
    DEFAULT_CHUNK_RUNS,
    auto_chunk_runs,
    execute,
    make_chunks,
    simulate_chunk,
    trace_chunk,
)
from ncsverify.runner.batch import (
    check_group,
    compatible_groups,
    invariant_context,
    invariant_options,
    simulate_group,
    simulate_runs,
    trace_runs,
)
from ncsverify.runner.build import (
    DEFAULT_SUBSTEP_S,
    batch_key,
    build_plant,
    controller_design,
    design_for_key,
    design_key,
    n_steps,
    reference_profile,
    run_delays,
    substep_s,
)
from ncsverify.runner.campaign import (
    CampaignOutcome,
    keep_traces,
    reuse_complete_results,
    run_campaign,
)
from ncsverify.runner.folder import (
    check_run_options,
    default_results_dir,
    hold_results_folder,
    open_results_folder,
    preflight,
)
from ncsverify.runner.latency import LATENCY_FILE, measure_latency
from ncsverify.runner.process import ProcessSettings, configure_process, process_settings
from ncsverify.runner.progress import Progress, say
from ncsverify.runner.records import (
    DELAY_FEATURES,
    DELAY_FEATURES_FILE,
    NEAR_TAU_MAX,
    delay_feature_columns,
    delay_feature_table,
    delay_features,
    design_record,
    recorded_runs,
)
from ncsverify.runner.replay import replay

__all__ = [
    "BACKENDS",
    "DEFAULT_CHUNK_RUNS",
    "DEFAULT_SUBSTEP_S",
    "DELAY_FEATURES",
    "DELAY_FEATURES_FILE",
    "LATENCY_FILE",
    "NEAR_TAU_MAX",
    "CampaignOutcome",
    "ProcessSettings",
    "Progress",
    "auto_chunk_runs",
    "batch_key",
    "build_plant",
    "check_group",
    "check_run_options",
    "compatible_groups",
    "configure_process",
    "controller_design",
    "default_results_dir",
    "delay_feature_columns",
    "delay_feature_table",
    "delay_features",
    "design_for_key",
    "design_key",
    "design_record",
    "execute",
    "hold_results_folder",
    "invariant_context",
    "invariant_options",
    "keep_traces",
    "make_chunks",
    "measure_latency",
    "n_steps",
    "open_results_folder",
    "preflight",
    "process_settings",
    "recorded_runs",
    "reference_profile",
    "replay",
    "reuse_complete_results",
    "run_campaign",
    "run_delays",
    "say",
    "simulate_chunk",
    "simulate_group",
    "simulate_runs",
    "substep_s",
    "trace_chunk",
    "trace_runs",
]
