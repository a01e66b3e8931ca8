"""`lvmd drivers`: the registered drivers, simulators and scenarios."""

from __future__ import annotations

import argparse

from lvmd.cli.args import Subparsers


def add_parser(sub: Subparsers) -> None:
    g = sub.add_parser("drivers", help="list registered drivers, simulators and scenarios")
    g.add_argument("--options", action="store_true", help="also each driver's [[device]] options (name, type, default)")
    g.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import drivers
    import sims
    from lvmd.plugins import registry

    for group, table in (("drivers", registry("lvmd.drivers")), ("simulators", registry("lvmd.sims"))):
        print(f"{group}:")
        for name, spec in sorted(table.items()):
            print(f"  {name:<14} {spec}")
            if group == "drivers" and args.options:
                for o in drivers.driver_class(name).declared_options:
                    print(f"      {o.describe()}")
    print("scenarios:")
    for name, text in sims.SCENARIOS.items():
        print(f"  {name:<14} {text}")
    return 0
