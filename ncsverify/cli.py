"""Command line front end: ``python -m ncsverify COMMAND``.

Each subcommand is registered by a small ``_add_<name>`` function that imports its module lazily,
so ``--help`` stays fast and a missing optional extra only affects its own command.
Exit codes: 0 success (``run``: every gate passes), 1 a gate failed, 2 bad input, usage or
environment, 3 inconclusive (a gate is undecided: more runs would decide it), 4 runs errored
(they could change a gate's decision) or an internal error (the full traceback is written to a
file whose path is printed), 130 interrupted, 141 the reader of stdout went away (``ncsverify
plant | head``). :func:`main` guarantees that a user sees a one-line message on stderr, never a
raw traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime
import math
import os
import shlex
import signal
import sys
import tempfile
import threading
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from ncsverify.errors import ConfigError, NcsVerifyError

if TYPE_CHECKING:
    from ncsverify.ci_report import CampaignSummary

EXIT_USAGE = 2
EXIT_INTERNAL = 4
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 128 + 13  # what a shell reports for a process ended by SIGPIPE

#: The flag of each Python parameter an error can name (``ncsverify.errors.Param``): the library
#: raises with the parameter (``n_jobs=0``), the CLI reports the flag the user typed (``--jobs 0``).
PARAMETER_FLAGS = {
    "n_jobs": "--jobs",
    "runs": "--runs",
    "chunk_runs": "--chunk-runs",
    "backend": "--backend",
    "scheduler": "--scheduler",
    "out_dir": "--out",
    "junit": "--junit",
    "resume": "--resume",
    "run_index": "--run",
}


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line naming the flag, exit 2 (argparse prints the usage too); every
    subcommand's help shows the defaults (:class:`_HelpFormatter`)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        with contextlib.suppress(OSError):
            print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends "(default: X)" to an option's help, except where there is no default to show
    (None, False, an empty list) or the help already says it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        nothing = action.default is None or action.default is False or action.default == []
        if "default" in text or nothing or action.default is argparse.SUPPRESS:
            return text
        return super()._get_help_string(action) or ""


class _Choices:
    """``choices=`` read from a registry tuple in a module imported only when a value is checked
    or a subcommand's help is shown (``ncsverify --help`` stays fast)."""

    def __init__(self, module: str, name: str) -> None:
        self._where = (module, name)

    def _values(self) -> tuple[str, ...]:
        import importlib

        module, name = self._where
        return tuple(getattr(importlib.import_module(module), name))

    def __contains__(self, value: object) -> bool:
        return value in self._values()

    def __iter__(self):
        return iter(self._values())

    def __len__(self) -> int:
        return len(self._values())


def _add_plant(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plant", help="print drivetrain modes, shuffle frequencies, steady states")
    p.add_argument("--gear", type=int, default=1, help="gear number")

    def run(args: argparse.Namespace) -> int:
        from ncsverify.plant.summary import plant_summary

        print(plant_summary(gear=args.gear))
        return 0

    p.set_defaults(func=run)


def _add_can_bound(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "can-bound", help="worst-case CAN response times and chain tau_max of a bus (TOML or DBC)"
    )
    p.add_argument("bus", help="bus file: .toml (ncsverify schema) or .dbc (GenMsgCycleTime)")
    p.add_argument("--bitrate", type=float, default=None, help="bit/s; overrides the file's")
    p.add_argument(
        "--chain",
        action="append",
        default=[],
        metavar="SENSOR,ACTUATOR",
        help="extra control chain by message names (repeatable)",
    )
    p.add_argument(
        "--controller-time-ms", type=float, default=0.0, help="controller time of --chain chains"
    )
    p.add_argument(
        "--aperiodic", type=_aperiodic, default=None, metavar="skip|min-interval=MS",
        help="DBC event messages (no GenMsgCycleTime): 'skip' excludes them (listed; their "
        "interference is then not counted), 'min-interval=MS' analyses them as sporadic, at most "
        "one per MS ms (deadline MS ms); without it such a file is refused",
    )  # fmt: skip

    def run(args: argparse.Namespace) -> int:
        from ncsverify.network.summary import can_bound_report

        report = can_bound_report(
            args.bus,
            bitrate_bps=args.bitrate,
            chains=args.chain,
            controller_time_s=args.controller_time_ms * 1e-3,
            aperiodic="error" if args.aperiodic is None else args.aperiodic,
        )
        print(report.text)
        return 0 if report.schedulable else 1

    p.set_defaults(func=run)


def _aperiodic(text: str) -> str | float:
    """``--aperiodic``: ``skip`` or ``min-interval=MS`` (a positive number of ms) -> the policy
    of ``ncsverify.network.can_config.read_dbc`` (a minimum interval in seconds)."""
    if text == "skip":
        return text
    name, _, value = text.partition("=")
    try:
        ms = float(value) if name == "min-interval" else math.nan
    except ValueError:
        ms = math.nan
    if not (math.isfinite(ms) and ms > 0):
        raise argparse.ArgumentTypeError(
            f"expected 'skip' or 'min-interval=MS' with MS a positive number of milliseconds, "
            f"got {text!r}"
        )
    return ms * 1e-3


def _add_validate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("validate", help="check a campaign file and print what it samples")
    p.add_argument("file", help="campaign TOML file")

    def run(args: argparse.Namespace) -> int:
        from ncsverify.campaign.summary import campaign_summary_text

        print(campaign_summary_text(args.file), flush=True)  # a closed pipe: main() handles it
        return 0

    p.set_defaults(func=run)


def _add_run(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run a campaign and decide its gates",
        description="Run a campaign and decide each gated invariant: PASS when the upper "
        "confidence bound on its violation probability is below its target, FAIL when the lower "
        "bound is above it (or on any violation of a hard invariant), else INCONCLUSIVE.",
        epilog="exit codes: 0 every gate passes; 1 a gate fails; 2 bad campaign, flag or "
        "environment; 3 inconclusive (more runs would decide it); 4 errored runs could change a "
        "gate's decision, or an internal error",
    )
    p.add_argument("file", help="campaign TOML file")
    p.add_argument(
        "--runs", type=int,
        help="override the file's number of runs (with --until-decided: the most runs to use)",
    )  # fmt: skip
    p.add_argument(
        "--until-decided", action="store_true",
        help="sequential stopping: add runs in batches (statistics.batch_runs) until every gate "
        "is decided by Wald's SPRT, or --max-runs is reached",
    )  # fmt: skip
    p.add_argument(
        "--max-runs", type=int, default=None,
        help="with --until-decided: the most runs to use (default: the file's runs)",
    )  # fmt: skip
    p.add_argument("--jobs", type=int, default=1, help="worker processes")
    p.add_argument("--out", help="results folder (default reports/<campaign name>)")
    p.add_argument("--junit", help="also write JUnit XML here")
    p.add_argument("--resume", action="store_true", help="complete an interrupted campaign")
    p.add_argument(
        "--backend", default="loky", choices=_Choices("ncsverify.runner", "BACKENDS"),
        help="loky: local worker processes; dask: a dask cluster (--scheduler)",
    )  # fmt: skip
    p.add_argument("--scheduler", help="dask scheduler address, with --backend dask")
    p.add_argument(
        "--chunk-runs",
        type=int,
        default=None,
        help="runs simulated together (default: automatic, memory-capped)",
    )
    p.add_argument("--no-report", action="store_true", help="do not write the HTML report")

    def run(args: argparse.Namespace) -> int:
        from ncsverify.campaign import load_campaign
        from ncsverify.runner import configure_process, default_results_dir, run_campaign

        # The CLI owns its process: faster allocation, forked workers, Ctrl-C saves the chunks.
        configure_process()
        spec = load_campaign(args.file)
        out = Path(args.out) if args.out else default_results_dir(spec.name)
        args.results_dir = out
        command = [_python(), "-m", "ncsverify", *args.argv]
        if args.max_runs is not None and not args.until_decided:
            raise ConfigError("--max-runs needs --until-decided (or use --runs)")
        if args.max_runs is not None and args.runs is not None:
            raise ConfigError("give --runs or --max-runs, not both")
        runs = args.runs if args.max_runs is None else args.max_runs
        try:
            outcome = run_campaign(
                spec, out_dir=out, runs=runs, until_decided=args.until_decided, n_jobs=args.jobs,
                backend=args.backend, scheduler=args.scheduler, resume=args.resume,
                chunk_runs=args.chunk_runs, junit=args.junit, command_line=command,
            )  # fmt: skip
        except KeyboardInterrupt:
            _interrupted_message(out, runs or spec.runs, command)
            return EXIT_INTERRUPTED
        print(_verdict_text(outcome.summary, out))
        if not args.no_report:
            print(f"writing the HTML report to {out / 'index.html'}", file=sys.stderr, flush=True)
            report = _write_report(out)
            if report is not None:
                print(f"report: {report}")
        return outcome.exit_code

    p.set_defaults(func=run)


def _python() -> str:
    """``python`` if that is this interpreter on PATH, else this interpreter's full path (so a
    printed command runs with the installation that printed it)."""
    import shutil

    found = shutil.which("python")
    same = found is not None and os.path.realpath(found) == os.path.realpath(sys.executable)
    return "python" if same else sys.executable


def _interrupted_message(out: Path, total: int, command: list[str]) -> None:
    """How much of an interrupted campaign is saved, and the command that completes it."""
    from ncsverify.results import chunk_files, finished_runs

    try:
        saved = len(finished_runs(out))
    except NcsVerifyError:
        saved = len(chunk_files(out))
        what = f"{saved} chunks are"
    else:
        what = f"{saved} of {total} runs are"
    resume = command if "--resume" in command else [*command, "--resume"]
    print(
        f"ncsverify run: interrupted: {what} saved in {out}; complete the campaign with: "
        f"{shlex.join(resume)}",
        file=sys.stderr,
    )


def _verdict_text(summary: CampaignSummary, out: Path) -> str:
    """The terminal's verdict: one line per invariant with its decision, then the errors."""
    from ncsverify.invariants import margin_text

    n_err = summary.runs_errored
    head = f"verdict: {summary.verdict.upper()} ({summary.runs_done} runs"
    head += f", {n_err} errored)" if n_err else ")"
    lines = [f"results: {out}", head, f"  decision rule: {summary.procedure.text}"]
    for name, inv in summary.invariants.items():
        decision = inv.decision
        if decision == "disabled":
            continue
        if decision == "not-applicable":
            lines.append(f"  {name}: not applicable to this controller")
            continue
        worst = inv.worst.margin if inv.worst is not None else None
        target = "hard" if inv.target_p == 0 else f"target {inv.target_p:.3g}"
        text = {
            "pass": "PASS", "fail": "FAIL", "not-gated": "not gated",
            "errored": "UNDECIDED: errored runs could change it",
            "inconclusive": "INCONCLUSIVE"
            + (f", {inv.more_runs_needed} more clean runs would decide it"
               if inv.more_runs_needed > 0 and summary.stopping == "fixed" else ""),
        }[decision]  # fmt: skip
        lines.append(
            f"  {name} ({inv.role}): {inv.violations}/{inv.checked} runs violated, "
            f"worst margin {margin_text(name, worst, unit=inv.unit)}, "
            f"p in [{inv.lower:.3g}, "
            f"{inv.upper:.3g}] ({inv.confidence:.0%}), {target}: {text}"
        )
        if inv.excluded or inv.violations:
            lines.append(f"      {inv.reading}")
    if n_err:
        lines.append(f"  {n_err} runs raised an error (evidence of nothing):")
        lines += [f"    {m.runs}× {m.message} (first: run {m.first_run})"
                  for m in summary.error_messages]  # fmt: skip
    latency = summary.latency or {}
    if latency.get("steps"):
        lines.append(
            f"  latency (wall time, not part of the evidence unless gated): median step time "
            f"up to {latency['max_median_s'] * 1e3:.3g} ms over {len(latency['steps'])} steps, "
            f"budget {latency['budget_s'] * 1e3:.3g} ms, {latency['decision']}"
        )
    return "\n".join(lines)


def _write_report(results_dir: Path) -> Path | None:
    try:
        from ncsverify.report import render_report
    except ImportError:
        return None
    return render_report(results_dir, results_dir / "index.html")


def _add_replay(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="re-simulate one run of a results folder from its seed")
    p.add_argument("results", help="results folder written by `run`")
    p.add_argument("--run", type=int, required=True, help="run index")
    p.add_argument("--out", help="where to write the trace (default RESULTS/replay)")
    p.add_argument("--plot", help="write the Fig. 7/9 panels to this PNG file")

    def run(args: argparse.Namespace) -> int:
        from ncsverify._preflight import check_writable_file, check_writable_folder
        from ncsverify.invariants import INVARIANTS, shown_margin, shown_unit
        from ncsverify.results import read_manifest, read_results
        from ncsverify.runner import replay

        read_manifest(args.results)  # a results folder, before anything is simulated
        args.results_dir = Path(args.results)
        out = Path(args.out) if args.out else Path(args.results) / "replay"
        check_writable_folder(out, f"--out {str(out)!r}")
        if args.plot:
            check_writable_file(args.plot, "--plot")
        run_spec, row, frame = replay(args.results, args.run)
        signals = _signals(run_spec.plant)
        out.mkdir(parents=True, exist_ok=True)
        trace_path = out / f"run_{args.run:06d}.parquet"
        frame.to_parquet(trace_path, index=False)
        stored = read_results(args.results).set_index("run_index").loc[args.run]
        same = True
        for name in INVARIANTS:
            new, old = row.get(f"{name}_margin"), stored.get(f"{name}_margin")
            if new is None or old is None:
                continue
            match = new == old or (new != new and old != old)  # every margin, exactly
            same &= bool(match)
            print(f"{name}: stored {shown_margin(name, old):.6g}  replayed "
                  f"{shown_margin(name, new):.6g} {shown_unit(name, signals)}"
                  f"{'' if match else '  DIFFERS'}")  # fmt: skip
        print(f"outcome: stored {stored['outcome']}, replayed {row['outcome']}")
        print(f"trace: {trace_path}")
        if args.plot:
            _plot(frame, args.plot, title=f"run {args.run} of {args.results}",
                  plant=run_spec.plant)  # fmt: skip
            print(f"plot: {args.plot}")
        return 0 if same else 1

    p.set_defaults(func=run)


def _signals(plant):
    """The names and units of a run's plant (``RunSpec.plant``)."""
    from ncsverify.plant.base import signals_of
    from ncsverify.runner import build_plant

    return signals_of(build_plant(plant))


def _plot(frame, path: str, *, title: str, plant=None) -> None:
    from ncsverify.report.figures import plot_run_panels

    figure = plot_run_panels(frame, title=title, signals=None if plant is None else _signals(plant))
    figure.savefig(path, dpi=110)


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="run one closed loop of a named scenario")
    p.add_argument(
        "--scenario", default="acceleration",
        choices=_Choices("ncsverify.sim.references", "NAMED_PROFILES"),
        help="the paper's named reference profile",
    )  # fmt: skip
    p.add_argument(
        "--delay", default="uniform", choices=tuple(_simulate_delays(0.0)),
        help="delay process of both channels, bounded by --tau-max-ms",
    )  # fmt: skip
    p.add_argument("--tau-max-ms", type=float, default=17.0, help="delay bound τmax (ms)")
    p.add_argument("--seed", type=int, default=1, help="campaign seed of the one run")
    p.add_argument(
        "--fidelity", default="sampled",
        choices=_Choices("ncsverify.sim.engine", "FIDELITIES"),
        help="when a delivered message takes effect: at the next sample, or on arrival",
    )  # fmt: skip
    p.add_argument(
        "--controller", default="mpc",
        choices=_Choices("ncsverify.sim.controller_node", "CONTROLLERS"),
        help="the robust MPC, or the saturated-LQR baseline",
    )  # fmt: skip
    p.add_argument("--plot", help="write the Fig. 7/9 panels to this PNG file")
    p.add_argument("--csv", help="write the full trace to this CSV file")

    def run(args: argparse.Namespace) -> int:
        import pandas as pd

        from ncsverify._validation import check_choice
        from ncsverify.campaign import expand, parse_campaign
        from ncsverify.invariants import INVARIANTS, LABELS, ROLES, margin_text, shown_unit
        from ncsverify.runner import invariant_options, simulate_runs, trace_runs

        tau = args.tau_max_ms / 1e3
        delays = _simulate_delays(tau)
        check_choice("--delay", args.delay, delays)
        spec = parse_campaign(
            {
                "name": f"simulate-{args.scenario}", "seed": args.seed, "runs": 1,
                # The default design and plant (the paper's drivetrain, 1st gear).
                "network": {
                    "design_tau_max_s": tau, "sensor_to_controller": delays[args.delay],
                    "controller_to_actuator": delays[args.delay],
                },
                "reference": {"kind": "named", "name": args.scenario},
                "controller": {"kind": args.controller},
                "simulation": {"fidelity": args.fidelity, "Ts_s": 0.005},
            },
            source="command line",
        )  # fmt: skip
        (run_spec,) = expand(spec)
        (row,) = simulate_runs([run_spec], invariant_options(spec))
        ((_, frame),) = trace_runs([run_spec])
        speed, lam = frame["output"].to_numpy(), float(frame["lam"].iloc[-1])
        print(f"{args.scenario}: final speed {speed[-1]:.2f} km/h, peak |axle wrap| "
              f"{frame['axle_wrap'].abs().max():.3f} rad/s, final λ* "
              f"{'n/a' if lam != lam else f'{lam:.4g}'}, "
              f"fallback steps {int((frame['fallback'] != 0).sum())}")  # fmt: skip
        for name in INVARIANTS:
            passed = row[f"{name}_pass"]
            verdict = "not checked" if passed is pd.NA else "holds" if passed else "VIOLATED"
            margin = margin_text(name, row[f"{name}_margin"],
                                 unit=shown_unit(name, _signals(run_spec.plant)))
            print(f"  {name}: margin {margin}  {verdict}  "
                  f"({ROLES[name]}: {LABELS[name]})")  # fmt: skip
        if row["I10_pass"] is False:
            _print_unreachable(frame, row["I10_margin"], row["I10_t_worst_s"])
        if args.csv:
            frame.to_csv(args.csv, index=False)
        if args.plot:
            _plot(frame, args.plot, title=f"{args.scenario}, {args.delay} delays up to "
                  f"{args.tau_max_ms:g} ms, {args.fidelity}, seed {args.seed}")  # fmt: skip
            print(f"plot: {args.plot}")
        return 0

    p.set_defaults(func=run)


def _simulate_delays(tau: float) -> dict[str, dict[str, object]]:
    """The delay processes ``simulate --delay`` offers, each bounded by ``tau`` seconds."""
    tables: tuple[dict[str, object], ...] = (
        {"kind": "uniform", "tau_max_s": tau},
        {"kind": "constant", "delay_s": tau},
        {"kind": "truncated_exponential", "scale_s": tau / 3, "tau_max_s": tau},
    )
    # Named by their kinds (``exponential`` for the truncated exponential).
    return {str(t["kind"]).removeprefix("truncated_"): t for t in tables}


def _print_unreachable(frame, margin: float, t_start_s: float) -> None:
    """The worst unreachable segment of I10: its start, reference, duration and time needed."""
    import numpy as np

    from ncsverify.sim.references import segment_bounds

    ref = frame["reference"].to_numpy()[None]
    k = int(np.argmin(np.abs(frame["t_s"].to_numpy() - t_start_s)))
    start, end = segment_bounds(ref)
    duration = (end[0, k] - start[0, k] + 1) * (frame["t_s"].iloc[1] - frame["t_s"].iloc[0])
    print(f"  I10: the segment at {t_start_s:g} s (reference {ref[0, k]:g}) lasts {duration:.3g} s "
          f"but needs {duration - margin:.4g} s at the input bounds: out of the actuator's "
          "authority, not a controller failure")


def _add_report(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report",
        help="write the self-contained HTML report of a results folder (or compare two)",
    )
    p.add_argument("results", nargs="?", help="results folder (from `run --out`)")
    p.add_argument(
        "--compare", nargs=2, metavar=("OLD", "NEW"), default=None,
        help="write the comparison page of result set NEW against OLD instead",
    )  # fmt: skip
    p.add_argument(
        "-o", "--output", default=None, metavar="FILE",
        help="HTML file to write (default: RESULTS/index.html, or NEW/compare.html with "
        "--compare)",
    )  # fmt: skip

    def run(args: argparse.Namespace) -> int:
        from pathlib import Path

        from ncsverify._preflight import check_writable_file
        from ncsverify.errors import ConfigError
        from ncsverify.report import render_comparison, render_report

        if args.compare is not None:
            if args.results is not None:
                raise ConfigError("give either RESULTS or --compare OLD NEW, not both")
            old, new = args.compare
            out = args.output or Path(new) / "compare.html"
            check_writable_file(out, "-o")
            path = render_comparison(old, new, out)
        else:
            if args.results is None:
                raise ConfigError("report needs a RESULTS folder (or --compare OLD NEW)")
            out = args.output or Path(args.results) / "index.html"
            check_writable_file(out, "-o")
            args.results_dir = Path(args.results)
            path = render_report(args.results, out)
        print(f"report written to {path}")
        return 0

    p.set_defaults(func=run)


def _add_estimate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "estimate",
        help="estimate a rare violation probability (importance sampling, subset simulation)",
        description="Estimate the probability that a run of the campaign violates one "
        "invariant, far below 1/runs: cross-entropy importance sampling of the campaign's own "
        "delay, loss and parameter distributions (exact likelihood ratios), or subset "
        "simulation on the invariant's margin. Every simulated run is written like a campaign "
        "run and can be replayed.",
        epilog="exit codes: 0 estimate reported with a coefficient of variation at most "
        "--target-cov; 2 bad campaign or flag; 3 no estimate (degenerate weights, failure "
        "region not reached within the budget) or coefficient of variation above the target; "
        "4 runs errored, or an internal error",
    )
    p.add_argument("file", help="campaign TOML file")
    p.add_argument("--invariant", required=True, help="the invariant whose violation to estimate")
    p.add_argument(
        "--method", default="cross-entropy", choices=_Choices("ncsverify.estimate", "METHODS"),
        help="cross-entropy importance sampling, or subset simulation",
    )  # fmt: skip
    p.add_argument("--budget", type=int, default=20_000, help="simulations at most")
    p.add_argument(
        "--target-cov", type=float, default=0.3,
        help="cross-entropy stops its final sample once its coefficient of variation is this",
    )  # fmt: skip
    p.add_argument("--seed", type=int, help="the estimator's seed (default: the campaign's)")
    p.add_argument(
        "--per-stage", type=int, default=1000,
        help="simulations per cross-entropy stage or per subset level",
    )  # fmt: skip
    p.add_argument(
        "--tilt", default="normal", choices=_Choices("ncsverify.estimate.core", "FAMILIES"),
        help="cross-entropy tilt: normal mean shift of Φ⁻¹(u), or exponential tilt of u "
        "toward an end of each delay's range",
    )  # fmt: skip
    p.add_argument(
        "--segments", type=int, default=8,
        help="cross-entropy: each channel's messages share one tilt per segment of the run",
    )  # fmt: skip
    p.add_argument("--jobs", type=int, default=1, help="worker processes")
    p.add_argument("--out", help="results folder (default reports/<campaign name>-estimate-<I>)")

    def run(args: argparse.Namespace) -> int:
        from ncsverify.campaign import load_campaign
        from ncsverify.estimate.campaign import EstimateSettings, estimate_campaign
        from ncsverify.runner import configure_process, default_results_dir

        # The CLI owns its process: freed memory is kept for the next stage's arrays.
        configure_process(fork_workers=False, handle_signals=False)
        settings = EstimateSettings(
            invariant=args.invariant, method=args.method, budget=args.budget,
            target_cov=args.target_cov, seed=args.seed, per_stage=args.per_stage,
            tilt=args.tilt, segments=args.segments, jobs=args.jobs,
        )  # fmt: skip
        spec = load_campaign(args.file)
        out = (
            Path(args.out)
            if args.out
            else default_results_dir(f"{spec.name}-estimate-{args.invariant}")
        )
        args.results_dir = out
        command = [_python(), "-m", "ncsverify", *args.argv]
        outcome = estimate_campaign(spec, settings, out_dir=out, command_line=command)
        s = outcome.summary
        if s["reported"]:
            lo, hi = s["interval"]
            print(
                f"{args.invariant}: p = {s['probability']:.4g} "
                f"({100 * s['confidence']:.0f} % interval {lo:.3g} .. {hi:.3g}, CoV "
                f"{s['cov']:.3g}, ESS {s['ess']:.0f}) from {s['evaluations']} simulations"
            )
            if s["cov"] > settings.target_cov:
                print(f"coefficient of variation above --target-cov {settings.target_cov}")
        else:
            print(f"{args.invariant}: no estimate: {s['refused']}")
        if outcome.n_errored:
            print(f"{outcome.n_errored} runs errored: {'; '.join(s['errors'])}")
        if s["most_likely_failure"] is not None:
            print(
                f"most likely failing run: python -m ncsverify replay {out} "
                f"--run {s['most_likely_failure']}"
            )
        print(f"report: {out / 'estimate.html'}")
        return outcome.exit_code

    p.set_defaults(func=run)


def _add_falsify(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "falsify",
        help="search the campaign's declared support for a counterexample and shrink it",
        description="Minimise an invariant's margin (or the smallest over the gated ones) over "
        "everything the campaign samples, within its declared support (per-message delays and "
        "losses of both channels, plant parameters, the reference, the fidelity), then shrink a "
        "counterexample toward nominal while it stays one. Every run is stored with its delay "
        "sequences and replays exactly.",
        epilog="exit codes: 0 no counterexample found (not a proof); 1 a counterexample found; "
        "2 bad campaign, flag or environment; 4 runs raised and nothing was found, or an internal "
        "error",
    )
    p.add_argument("file", help="campaign TOML file")
    p.add_argument("--invariant", default="gated", help="I1..I10, I6_tracking, or gated")
    p.add_argument("--budget", type=int, default=1500, help="simulations per trial")
    p.add_argument(
        "--optimizer", default="cma", choices=_Choices("ncsverify.falsify.optimize", "OPTIMIZERS")
    )
    p.add_argument(
        "--encoding", default="segments",
        choices=_Choices("ncsverify.falsify.encoding", "ENCODINGS"),
        help="segments: piecewise-constant 4 -> 64 segments; bursts: (start, length, level)",
    )  # fmt: skip
    p.add_argument("--trials", type=int, default=10, help="independent trials")
    p.add_argument("--seed", type=int, default=None, help="trial seed (default: the campaign's)")
    p.add_argument("--population", type=int, default=16, help="simulations per generation")
    p.add_argument("--shrink-budget", type=int, default=400, help="simulations for shrinking")
    p.add_argument("--out", help="results folder (default reports/<campaign>-falsify-<inv>)")
    p.add_argument("--junit", help="also write JUnit XML here")

    def run(args: argparse.Namespace) -> int:
        from ncsverify.campaign import load_campaign
        from ncsverify.falsify.command import Settings, default_out, main
        from ncsverify.runner import configure_process

        # The CLI owns its process: freed memory is kept for the next population's arrays.
        configure_process(fork_workers=False, handle_signals=False)
        settings = Settings(
            invariant=args.invariant, budget=args.budget, optimizer=args.optimizer,
            encoding=args.encoding, trials=args.trials, seed=args.seed,
            population=args.population, shrink_budget=args.shrink_budget,
        )  # fmt: skip
        spec = load_campaign(args.file)
        out = Path(args.out) if args.out else default_out(spec, settings)
        args.results_dir = out
        command = [_python(), "-m", "ncsverify", *args.argv]
        return main(spec, settings, out=out, junit=args.junit, command_line=command)

    p.set_defaults(func=run)


def build_parser() -> argparse.ArgumentParser:
    from ncsverify import __version__

    parser = _Parser(
        prog="ncsverify",
        description="Monte Carlo robustness and verification of networked control systems "
        "(run as: python -m ncsverify COMMAND).",
        epilog="exit codes: 0 success (run: every gate passes); 1 a gate failed; 2 bad input, "
        "usage or environment; 3 inconclusive; 4 errored runs decide a gate, or an internal "
        "error; 130 interrupted",
    )  # fmt: skip
    parser.add_argument("--version", action="version", version=f"ncsverify {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_plant(sub)
    _add_can_bound(sub)
    _add_validate(sub)
    _add_run(sub)
    _add_replay(sub)
    _add_estimate(sub)
    _add_simulate(sub)
    _add_report(sub)
    _add_falsify(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; every failure becomes one line on stderr and an exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help, or a usage error already printed as one line
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    args.argv, args.results_dir = argv, None
    prefix = f"ncsverify {args.command}"
    # SIGTERM (kill, CI timeouts, systemd) is handled like Ctrl-C: work in flight is saved.
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        code = int(args.func(args))
        sys.stdout.flush()  # a closed pipe shows here, not after main has returned
        return code
    except NcsVerifyError as exc:
        _say(f"{prefix}: error: {exc.spelled(PARAMETER_FLAGS)}")
        return EXIT_USAGE
    except KeyboardInterrupt:
        _say(f"{prefix}: interrupted")
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # The reader of our output is gone (``| head``): nothing more to say to anyone.
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except MemoryError:
        _say(f"{prefix}: error: out of memory; lower --jobs, --chunk-runs or runs")
        return EXIT_USAGE
    except OSError as exc:
        if exc.filename is None:
            return _internal_error(prefix, exc, args.results_dir)
        _say(
            f"{prefix}: error: {exc.filename}: {exc.strerror or exc}; check the path, its "
            "permissions and the free space"
        )
        return EXIT_USAGE
    except Exception as exc:
        return _internal_error(prefix, exc, args.results_dir)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _say(line: str) -> None:
    with contextlib.suppress(OSError, ValueError):
        print(line, file=sys.stderr, flush=True)


def _internal_error(prefix: str, exc: BaseException, results_dir: Path | None) -> int:
    """A bug: its traceback goes to a file (in the results folder if there is one), the user
    gets one line saying where."""
    from ncsverify.results import is_results_folder

    text = "".join(traceback.format_exception(exc))
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
    name = f"ncsverify-error-{stamp}-{os.getpid()}.log"
    path = None
    with contextlib.suppress(OSError):
        if results_dir is not None and is_results_folder(results_dir):
            path = Path(results_dir) / name
            path.write_text(text, encoding="utf-8")
    if path is None or not path.is_file():
        with contextlib.suppress(OSError):
            fd, tmp = tempfile.mkstemp(prefix=name.removesuffix(".log") + "-", suffix=".log")
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(text)
            path = Path(tmp)
    where = f"full traceback in {path}" if path is not None else "no traceback file written"
    summary = (str(exc).strip().splitlines() or [""])[0][:200]
    _say(f"{prefix}: internal error: {type(exc).__name__}: {summary} ({where}; please report it)")
    return EXIT_INTERNAL


if __name__ == "__main__":
    raise SystemExit(main())
