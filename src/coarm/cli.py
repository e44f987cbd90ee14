"""The ``coarm`` command line (DESIGN §5).

Every command is a thin layer over the library: parse, call, report. A
:class:`~coarm.errors.CoarmError` becomes one line on stderr and exit status 1;
``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import sys

from . import __version__
from .errors import CoarmError

EXIT_ERROR = 1
EXIT_USAGE = 2


def _not_built(issue):
    def run(args):
        print(f"coarm {args.command}: not built yet (issue #{issue})", file=sys.stderr)
        return EXIT_USAGE

    return run


# command name -> (help, add_arguments(parser), run(args) -> exit status)
COMMANDS = {}


def _placeholder(name, help, issue, add_arguments):
    COMMANDS[name] = (f"{help} (not built yet: issue #{issue})", add_arguments, _not_built(issue))


def _fit_args(p):
    p.add_argument("demos", help="demonstrations: CSV file, rosbag2 bag or JIGSAWS task folder")
    p.add_argument("-o", "--output", required=True, help="model file to write (.npz)")


def _follow_args(p):
    p.add_argument("model", help="model file from coarm fit")
    p.add_argument("leader", help="leader stream CSV: t and every leader arm's pose columns")
    p.add_argument("-o", "--output", required=True, help="follower commands CSV to write")


def _inspect_args(p):
    p.add_argument("model", help="model file from coarm fit")


def _demo_args(p):
    p.add_argument("-o", "--output", default="coarm-demo", help="folder for figures, metrics and report")


def _json_args(p):
    p.add_argument("--json", metavar="PATH", help="also write the results as JSON")


_placeholder("fit", "learn a model from demonstrations", 3, _fit_args)
_placeholder("follow", "run the follower controller on a leader stream", 6, _follow_args)
_placeholder("inspect", "describe a model file", 3, _inspect_args)
_placeholder("demo", "the whole story on built-in data: demos, fit, run, plots, report", 6, _demo_args)
_placeholder("evaluate", "scenario metrics, ablations and baselines", 6, _json_args)
_placeholder("bench", "latency and build-time benchmarks", 4, _json_args)


def _scenario_args(p):
    from .scenarios import SCENARIOS

    p.add_argument("name", choices=sorted(SCENARIOS), help="built-in task")
    p.add_argument("-o", "--output", required=True, help="folder to write (created if missing)")
    p.add_argument("--seed", type=int, default=0, help="seed of the demonstrations and executions (default 0)")
    p.add_argument("--rate", type=float, default=125.0, help="demonstration sample rate, Hz (default 125)")
    p.add_argument("--control-rate", type=float, default=500.0, help="execution tick rate, Hz (default 500)")


def _scenario_run(args):
    from .scenarios import write_scenario

    def say(line):
        print(f"coarm scenario: {line}", file=sys.stderr, flush=True)

    write_scenario(args.output, args.name, seed=args.seed, rate=args.rate, control_rate=args.control_rate,
                   progress=say)
    return 0


COMMANDS["scenario"] = (
    "write a built-in task's demonstrations and simulated operator executions (leader stream + ground truth) as CSV",
    _scenario_args,
    _scenario_run,
)


def build_parser():
    """The argument parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="coarm",
        description="Semi-autonomous cooperative robot tasks learned from demonstration.",
    )
    parser.add_argument("--version", action="version", version=f"coarm {__version__}")
    parser.add_argument("--debug", action="store_true", help="show a traceback on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help_text, add_arguments, _) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add_arguments(p)
    return parser


def main(argv=None):
    """Run the command line; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    run = COMMANDS[args.command][2]
    try:
        return int(run(args) or 0)
    except CoarmError as e:
        if args.debug:
            raise
        print(f"coarm {args.command}: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"coarm {args.command}: interrupted", file=sys.stderr)
        return 130
