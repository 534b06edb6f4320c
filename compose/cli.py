"""`po4ao`: the project's front door. Subcommands run the services and inspect configurations."""

from __future__ import annotations

import argparse
import sys

SERVICES = {
    "plant": "the simulated AO plant",
    "actor": "PO4AO in the control loop",
    "learner": "trains the models, publishes versioned policy weights",
}
COMMANDS = {
    "run": ("po4ao.compose.run", "the paper's comparison in one command: integrator vs PO4AO on identical turbulence, then the report"),
    "bench": ("po4ao.compose.bench", "the controller benchmark: integrator, best gain, modal gains, predictive and PO4AO on every scenario and seed, then the tables"),
    "up": ("po4ao.compose.up", "start plant, actor and learner for live use; Ctrl-C stops them"),
    "console": ("po4ao.console.server", "the operator console of a running loop: a web page with its live state and controls"),
    "analyze": ("po4ao.analysis.analyze", "the paper's telemetry analyses of a run folder (figures + JSON)"),
}


def _scenarios(args: argparse.Namespace) -> int:
    from po4ao.common import config

    for name in config.scenario_names():
        c = config.load(name)
        print(f"{name:26s} V={c.star.magnitude:5.2f}  seeing {c.atmosphere.seeing_arcsec:.1f}\"  "
              f"DM {c.dm.n_valid} act, {c.control.n_controlled_modes} modes  "
              f"vibrations {c.vibration.frequencies_hz or '-'}")
    return 0


def _config(args: argparse.Namespace) -> int:
    from po4ao.common import config
    from po4ao.common.service import cli

    try:
        cfg = cli.config_from_args(args)
    except config.ConfigError as exc:
        print(f"po4ao config: {exc}", file=sys.stderr)
        return 2
    print(config.to_toml(cfg), end="")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from po4ao.common.service import cli

    p = argparse.ArgumentParser(prog="po4ao", description="PO4AO: reinforcement-learning control for adaptive optics over Zenoh.")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (_, what) in COMMANDS.items():
        sub.add_parser(name, help=f"{what} (see po4ao {name} --help)", add_help=False)
    for name, what in SERVICES.items():
        sub.add_parser(name, help=f"{what} (same as po4ao-{name}; see po4ao {name} --help)", add_help=False)
    sub.add_parser("scenarios", help="list the scenario presets").set_defaults(func=_scenarios)
    c = sub.add_parser("config", help="print the effective config of a scenario with overrides",
                       formatter_class=argparse.RawDescriptionHelpFormatter, epilog=cli.config_epilog())
    cli.add_config_args(c)
    c.set_defaults(func=_config)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and (argv[0] in SERVICES or argv[0] in COMMANDS):
        import importlib

        module = COMMANDS[argv[0]][0] if argv[0] in COMMANDS else f"po4ao.{argv[0]}.service"
        return importlib.import_module(module).main(argv[1:])
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
