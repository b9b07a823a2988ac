"""``sacclf check``: the certified region of a run's configuration, and its start states against it.

Examples::

    sacclf check --env nct
    sacclf check --env satellite --set filter.eta0=0.3 --condition both
    sacclf check --env examples.pvtol:PVTOL --json

Prints the certified level c* of V (every state with V(e) <= c* has a command in the box that meets
the filter's CLF condition at eta0 without slack), the method, its resolution and run time, the
sampled estimate and where the two disagree, the share of the start states inside, the worst start,
the largest eta0 at which the region holds every start, and what to change when starts lie outside.
Exits with status 1 when a start state of the configured condition lies outside the region.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from sacclf_core.commands.train import _positive_int


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}") from None
    if not v > 0.0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text!r}")
    return v


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "check", help="certify where the CLF condition is feasible inside the box, against the start states",
        description="Certify the largest sublevel set {V(e) <= c*} of the CLF on which some command in the actuator "
                    "box (and the system's input limits) meets the filter's CLF condition at eta0 without slack, "
                    "for the nominal model, by branch and bound on polar cells with a stated resolution; print c*, "
                    "a sampled estimate and where they disagree, the share of the start states inside, the worst "
                    "start and the largest eta0 at which the region holds every start. Exit status 1 when a start "
                    "of the configured condition lies outside.",
    )
    p.add_argument("--env", metavar="SYSTEM",
                   help="system: nct, satellite, or a user's System subclass by import path, e.g. "
                        "mypkg.plants:Pendulum (required unless --config)")
    p.add_argument("--config", type=Path, help="RunConfig JSON file (e.g. a run's config.json)")
    p.add_argument("--preset", choices=("default", "paper"), default="default",
                   help="'paper': the paper's configuration, its continuous condition among it (applied before --set)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. filter.eta0=0.3 or clf.q_scale=10 (repeatable)")
    p.add_argument("--condition", choices=("configured", "sampled", "continuous", "both"), default="configured",
                   help="which CLF condition to certify: the configured filter.condition (default), one, or both")
    p.add_argument("--starts", type=_positive_int, default=1000,
                   help="start states drawn (episode i's from reset(seed=7000000 + i), the shared ones; default 1000)")
    p.add_argument("--c-limit", type=_positive_float, default=None, metavar="C",
                   help="the search's outer level of V (default 10 x the largest V of the start states)")
    p.add_argument("--resolution", type=_positive_float, default=1 / 256,
                   help="finest cell width relative to the search radius and to a face (default 1/256 = 0.0039)")
    p.add_argument("--max-cells", type=_positive_int, default=20_000,
                   help="budget of cells per branch and bound (default 20000); the level certified stays sound")
    p.add_argument("--samples", type=_positive_int, default=2000, help="states of the sampled estimate (default 2000)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: the configured condition's certificate (its level under c_star), "
                        "the advice, and every certificate computed under 'certificates'")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from sacclf_core.certify import certify_config
    from sacclf_core.commands.train import resolve_config
    from sacclf_core.errors import ConfigError

    if args.env is None and args.config is None:
        raise ConfigError("--env is required (nct, satellite or module:Class) unless --config is given")
    cfg = resolve_config(argparse.Namespace(config=args.config, env=args.env, preset=args.preset, steps=None,
                                            seed=None, no_filter=False, overrides=args.overrides))
    configured = cfg.filter.condition
    names = {"configured": (configured,), "both": (configured, *({"sampled", "continuous"} - {configured}))}.get(
        args.condition, (args.condition,))
    certs = certify_config(cfg, conditions=names, starts=args.starts, c_limit=args.c_limit,
                           resolution=min(args.resolution, 0.5), max_cells=args.max_cells, samples=args.samples)
    main = certs[names[0]]
    if args.json:
        out = {**main.to_dict(), "configured": main.condition == configured, "advice": main.advice(),
               "certificates": {c: cert.to_dict() for c, cert in certs.items()}}
        print(json.dumps(out, indent=2))
    else:
        for cert in certs.values():
            tag = " [configured]" if cert.condition == configured else ""
            lines = cert.lines()
            print(lines[0] + tag)
            print("\n".join(lines[1:]))
            for line in cert.advice():
                print(f"  to change             {line}")
    if certs.get(configured) is not None and not certs[configured].all_inside:
        print(f"sacclf check: {1.0 - certs[configured].share_inside:.1%} of the start states lie outside the "
              f"certified region of the {configured} condition", file=sys.stderr)
        return 1
    return 0


__all__ = ["register", "run"]
