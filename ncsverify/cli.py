"""Command line front end: ``python -m ncsverify COMMAND``.

Each subcommand is registered by a small ``_add_<name>`` function that imports its module lazily,
so ``--help`` stays fast and a missing optional extra only affects its own command.
Exit codes: 0 success, 1 a verified property failed, 2 bad input or environment.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from ncsverify.errors import NcsVerifyError


def _add_plant(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plant", help="print drivetrain modes, shuffle frequencies, steady states")
    p.add_argument("--gear", type=int, default=1, help="gear number (default 1)")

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
        "--chain", action="append", default=[], metavar="SENSOR,ACTUATOR",
        help="extra control chain by message names (repeatable)",
    )
    p.add_argument(
        "--controller-time-ms", type=float, default=0.0, help="controller time of --chain chains"
    )

    def run(args: argparse.Namespace) -> int:
        from ncsverify.network.summary import can_bound_report

        report = can_bound_report(
            args.bus,
            bitrate_bps=args.bitrate,
            chains=args.chain,
            controller_time_s=args.controller_time_ms * 1e-3,
        )
        print(report.text)
        return 0 if report.schedulable else 1

    p.set_defaults(func=run)


def _add_validate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("validate", help="check a campaign file and print what it samples")
    p.add_argument("file", help="campaign TOML file")

    def run(args: argparse.Namespace) -> int:
        from ncsverify.campaign.summary import campaign_summary_text

        print(campaign_summary_text(args.file))
        return 0

    p.set_defaults(func=run)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ncsverify", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_plant(sub)
    _add_can_bound(sub)
    _add_validate(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except NcsVerifyError as exc:
        print(f"ncsverify {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
