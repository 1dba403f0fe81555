"""The options of `piezo-scanner check-controller --scenarios` and its output
(:mod:`piezo_scanner.app.scenarios` does the runs)."""

from __future__ import annotations


def add_scenario_args(p) -> None:
    """--scenarios [FILE ...] and the thresholds a scenario must meet."""
    from piezo_scanner.app.scenarios import SHIPPED, Thresholds

    t = Thresholds()
    p.add_argument(
        "--scenarios",
        nargs="*",
        default=None,
        metavar="FILE",
        help="run the law (--controller, --law) offline through each scenario, a params file "
        "with an inject section (docs/injection.md); none named: the shipped "
        + ", ".join(f"config/{s}.yaml" for s in SHIPPED),
    )
    p.add_argument(
        "--max-e-rms",
        type=float,
        default=t.max_e_rms_pct,
        help="--scenarios: the RMS tracking error allowed, %% of range; default "
        f"{t.max_e_rms_pct:g}",
    )
    p.add_argument(
        "--max-e-max",
        type=float,
        default=t.max_e_max_pct,
        help="--scenarios: the peak tracking error allowed, %% of range; default "
        f"{t.max_e_max_pct:g}",
    )
    p.add_argument(
        "--min-damping-db",
        type=float,
        default=t.min_damping_db,
        help="--scenarios: the damping of the resonance needed (a short multisine, open against "
        f"closed loop), dB; default {t.min_damping_db:g}",
    )
    p.add_argument("--json", action="store_true", help="--scenarios: the results as JSON")


def check_scenarios(args, spec) -> int:
    """Run ``spec``'s law through the scenarios of ``args``; a line per scenario. 0: every one
    passed, 1: one failed."""
    from piezo_scanner.app.scenarios import (
        Thresholds,
        format_result,
        run_scenario,
        scenario_paths,
    )

    if args.node is not None:
        from piezo_scanner.core.errors import PiezoScannerError

        raise PiezoScannerError(
            f"parameter 'NODE': {args.node!r} with --scenarios (accepted: no NODE, the "
            "scenarios run the law of --controller or --law offline; a node goes through one "
            "scenario as --config SCENARIO)"
        )
    limits = Thresholds(args.max_e_rms, args.max_e_max, args.min_damping_db)
    limits.check()
    results = []
    for path in scenario_paths(args.scenarios):
        r = run_scenario(path, spec, limits)
        results.append(r)
        if not args.json:
            print(format_result(r), flush=True)
    if args.json:
        import json
        import math

        def clean(v):  # NaN (no damping measured for an unstable loop): null
            return None if isinstance(v, float) and not math.isfinite(v) else v

        rows = [{k: clean(v) for k, v in r.as_dict().items()} for r in results]
        print(json.dumps({"scenarios": rows}))
    else:
        n = sum(r.passed for r in results)
        print(f"{spec.controller}: {n} of {len(results)} scenarios passed")
    return 0 if all(r.passed for r in results) else 1
