"""The ``tensor-coord`` command."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import re
import sys
import time
from functools import partial
from pathlib import Path
from typing import Any

EXIT_OK = 0  # solve: the final plan is conflict-free and every task is done
EXIT_FAILED = 1  # it failed: the endpoint refused, a key or model is missing, an internal error
EXIT_BAD_INPUT = 2
EXIT_FELL_SHORT = 3  # solve: it ran, but conflicts are left or tasks undone

EXIT_STATUS_HELP = """exit status:
  0  done (solve: the final plan is conflict-free and every task is done)
  1  failed: the LLM endpoint refused (key, model, request), a key or model is missing, an internal error
  2  bad input (a file, an option, a setting)
  3  solve ran, but the result falls short: conflicts left, or tasks undone"""


class CliError(Exception):
    """A user-facing problem: printed as one line, exit code 2."""


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return args.handler(args) or EXIT_OK
    except CliError as exc:
        print(f"tensor-coord: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("tensor-coord: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # one line, never a traceback
        from app.core.domain import DomainError
        from app.core.loop.planner import PlannerFailure

        if isinstance(exc, PlannerFailure):
            print(f"tensor-coord: {exc}", file=sys.stderr)
            return EXIT_FAILED
        if isinstance(exc, (DomainError, ValueError, OSError)):
            print(f"tensor-coord: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
        print(f"tensor-coord: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAILED


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tensor-coord",
        description=__doc__,
        epilog=EXIT_STATUS_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command")

    p = sub.add_parser("analyze", help="analyse a joint plan: CC, CP rank, conflicts, Tucker factors")
    p.add_argument(
        "file",
        help='joint-plan JSON {"plans": ..., "instance": {...}?}, or a lacam3 result.txt (with --instance) '
        "('-' for stdin); a plan is an action list or a position path in MovingAI coordinates",
    )
    p.add_argument("--instance", help="instance JSON file, when the plan file has none")
    _analysis_options(p)
    p.add_argument("--json", action="store_true", help="print the whole analysis as one JSON object")
    p.add_argument(
        "--detail",
        choices=["default", "full"],
        default="default",
        help="with --json: 'full' adds the CP factors (agents x R*, R* >= N), as POST /analyze?detail=full",
    )
    p.set_defaults(handler=cmd_analyze)

    p = sub.add_parser("preset", help="print one of the paper's configurations as instance JSON")
    p.add_argument("name", help="easy, medium, hard, very-hard or complex")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(handler=cmd_preset)

    p = sub.add_parser("import-movingai", help="turn a MovingAI .map + .scen pair into instance JSON")
    p.add_argument("map")
    p.add_argument("scen")
    p.add_argument("--agents", type=int, required=True, help="take the first K agents of the scenario")
    p.add_argument("--horizon", type=int, help="horizon T (default: derived, see docs)")
    p.add_argument(
        "--pickups",
        type=int,
        default=0,
        help="add K random pickups per agent, from the cells its start reaches; the derived horizon "
        "then counts the whole task",
    )
    p.add_argument("--seed", type=int, default=0, help="the seed of the pickups drawn")
    p.set_defaults(handler=cmd_import_movingai)

    p = sub.add_parser(
        "solve",
        help="plan, analyse and refine until the joint plan is conflict-free",
        epilog=EXIT_STATUS_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", nargs="?", help="instance JSON ('-' for stdin)")
    p.add_argument("--preset", help="a preset name instead of a file")
    p.add_argument("--seed", type=int, default=0, help="preset seed and the solve's seed")
    p.add_argument("--planner", choices=["builtin", "openai", "azure"], default="builtin")
    p.add_argument("--method", choices=["tensor_coord", "independent", "round_robin", "joint"], default="tensor_coord")
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--detector", choices=["exact", "residual", "union"], default="exact")
    p.add_argument(
        "--repair",
        choices=["auto", "cbs", "lacam", "none"],
        default="auto",
        help="how to fix what the loop leaves in conflict (see docs/configuration.md)",
    )
    p.add_argument(
        "--repair-time-limit",
        type=float,
        default=None,
        help="seconds repair may take (default: 7; above 500 agents 0.02 per agent, the refinement then bounded "
        "by the first solution's time; see docs/configuration.md)",
    )
    p.add_argument("--noise", type=float, default=0.0, help="built-in planner: chance to ignore constraints")
    p.add_argument("--model", help="LLM model or deployment name (else TENSORCOORD_LLM_MODEL)")
    p.add_argument(
        "--reasoning-effort",
        choices=["minimal", "low", "medium", "high"],
        help="reasoning models: how much they think (else TENSORCOORD_LLM_REASONING_EFFORT)",
    )
    p.add_argument("--profile", help="an LLM profile of TENSORCOORD_LLM_PROFILES (it decides the planner's kind)")
    p.add_argument("--max-total-tokens", type=int, help="LLM tokens the solve may spend (the loop stops before)")
    p.add_argument("--max-cost-usd", type=float, help="US dollars the solve may spend (from the profile's prices)")
    p.add_argument(
        "--fallback",
        choices=["wait", "builtin"],
        default="wait",
        help="what replaces an LLM plan that stays invalid after one retry",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print the result as JSON: each iteration as GET /jobs/{id}/iterations/{k} gives it, and `usage` "
        "(planner calls, tokens, fallbacks, errors by kind) as GET /jobs/{id}",
    )
    p.add_argument(
        "--rank-time-limit",
        type=float,
        default=10.0,
        help="seconds each iteration's CP rank search may take (past them R* is an upper bound)",
    )
    p.add_argument(
        "--compact-above",
        type=int,
        default=None,
        metavar="STEPS",
        help="with --json: above this many actions in all, plans as run-length strings and no positions "
        "(docs/plans.md; default that of TENSORCOORD_COMPACT_PLANS_ABOVE, see docs/configuration.md)",
    )
    p.add_argument(
        "--no-analysis",
        action="store_true",
        help="leave out the CP rank search (CC, R*): the plans, their exact conflicts and Tucker only",
    )
    p.add_argument(
        "--keep-cp-factors",
        action="store_true",
        help="keep every analysis' CP factors (agents x R*: they grow with agents squared)",
    )
    p.add_argument(
        "--detail",
        choices=["default", "full"],
        default="default",
        help="with --json: 'full' adds each iteration's constraint lists (paths, texts), the planner "
        "calls' prompts and answers and, with --keep-cp-factors, the CP factors",
    )
    p.add_argument(
        "--export-lacam",
        metavar="FILE",
        help="also write the final plans in lacam3's result.txt format (what mapf-visualizer reads)",
    )
    p.set_defaults(handler=cmd_solve)

    p = sub.add_parser("serve", help="run the web service and dashboard")
    p.add_argument("--host", default=None, help="default 127.0.0.1 (TENSORCOORD_HOST)")
    p.add_argument("--port", type=int, default=None, help="default 8000 (TENSORCOORD_PORT)")
    p.set_defaults(handler=cmd_serve)

    p = sub.add_parser("worker", help="distributed shape: run solves from the PostgreSQL job queue")
    p.add_argument(
        "--concurrency",
        type=int,
        default=None,
        help="solves at once in this worker (default TENSORCOORD_MAX_CONCURRENT_JOBS, 2)",
    )
    p.set_defaults(handler=cmd_worker)

    p = sub.add_parser("db", help="database maintenance")
    db_sub = p.add_subparsers(dest="db_command")
    up = db_sub.add_parser("upgrade", help="apply the Alembic migrations (and on PostgreSQL procrastinate's schema)")
    up.add_argument("--url", help="database URL (default: TENSORCOORD_DATABASE_URL or the SQLite default)")
    up.set_defaults(handler=cmd_db_upgrade)

    p = sub.add_parser("llm-cache", help="move recorded LLM answers (config.llm.cache) between databases")
    cache_sub = p.add_subparsers(dest="cache_command")
    for name, what in (
        ("export", "write every recorded answer to FILE, one JSON object per line ('-': standard output)"),
        ("import", "store the answers of FILE, one JSON object per line ('-': standard input)"),
    ):
        c = cache_sub.add_parser(name, help=what)
        c.add_argument("file")
        c.add_argument("--url", help="database URL (default: TENSORCOORD_DATABASE_URL or the SQLite default)")
        c.set_defaults(handler=cmd_llm_cache)

    p = sub.add_parser("bench", help="reproduce the paper's experiments, or measure at MovingAI scale")
    bench_sub = p.add_subparsers(dest="bench_command")
    paper = bench_sub.add_parser("paper", help="Table 1, Figure 4 and the detector study, written under docs/results")
    paper.add_argument("--planner", choices=["builtin", "openai", "azure"], default="builtin")
    paper.add_argument("--seeds", type=int, default=5)
    paper.add_argument(
        "--profile",
        action="append",
        help="an LLM profile (repeat it to compare several; each writes under OUT/profile-NAME)",
    )
    paper.add_argument("--noise", type=float, default=None, help="built-in planner noise (default: documented)")
    paper.add_argument("--out", default="docs/results", help="output folder")
    paper.set_defaults(handler=cmd_bench_paper)
    movingai = bench_sub.add_parser(
        "movingai", help="the MovingAI maps x agent counts: loop, loop + repair, repair alone and pymapf's LaCAM"
    )
    movingai.add_argument("--maps", nargs="+", help="shipped maps (default: all five, unless --pair is given)")
    movingai.add_argument(
        "--pair",
        nargs=2,
        action="append",
        metavar=("MAP", "SCEN"),
        default=[],
        help="a .map and .scen file of any MovingAI benchmark (repeat for more)",
    )
    movingai.add_argument("--lacam3", metavar="PATH", help="a built lacam3 binary (Kei18/lacam3): run it alongside")
    movingai.add_argument("--agents", nargs="+", type=int, help="agent counts (default: documented per map)")
    movingai.add_argument("--time-limit", type=float, default=None, help="seconds per instance and mode (default 30)")
    movingai.add_argument("--out", default="docs/results", help="output folder")
    movingai.set_defaults(handler=cmd_bench_movingai)
    return parser


def _analysis_options(p: argparse.ArgumentParser) -> None:
    from app.core.models import AnalysisParams

    for name in ("gamma", "epsilon", "tau", "seed", "rank_time_limit"):
        field = AnalysisParams.model_fields[name]
        p.add_argument(
            f"--{name.replace('_', '-')}",
            dest=name,
            type=field.annotation,
            default=field.default,
            help=field.description,
        )


# ---------------------------------------------------------------- input


def read_text(path: str) -> str:
    try:
        return sys.stdin.read() if path == "-" else Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CliError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CliError(f"{path}: cannot read ({exc})") from None


def read_json(path: str, text: str | None = None) -> Any:
    text = read_text(path) if text is None else text
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise CliError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None


_CELL_LINES = re.compile(r"\[\s+(-?\d+),\s+(-?\d+)\s+\]")


def _limits():
    """The size limits of instances and joint plans, from the service's settings (``TENSORCOORD_MAX_*``)."""
    from app.service.settings import Settings

    return Settings().limits


def _print_json(data: Any, indent: int | None = None) -> None:
    """Compact JSON, or indented with each [x, y] cell kept on one line."""
    text = json.dumps(data, indent=indent, separators=None if indent else (",", ":"))
    if indent:
        text = _CELL_LINES.sub(r"[\1, \2]", text)
    sys.stdout.write(text + "\n")


# ---------------------------------------------------------------- commands


def cmd_analyze(args) -> int:
    from pydantic import ValidationError

    from app.core.domain import parse_instance, parse_joint_plan
    from app.core.tensor.analysis import analyze

    text = read_text(args.file)
    is_lacam_result = text.lstrip().startswith("agents=")
    if is_lacam_result and not args.instance:
        raise CliError(f"{args.file}: a lacam3 result file needs --instance (the instance its paths are on)")
    document = text if is_lacam_result else read_json(args.file, text)
    if isinstance(document, dict) and "plans" in document:
        plans, instance = document["plans"], document.get("instance")
    else:
        plans, instance = document, None
    if args.instance:
        instance = read_json(args.instance)
    limits = _limits()
    instance = parse_instance(instance, "instance", limits) if instance is not None else None
    params = {name: getattr(args, name) for name in ("gamma", "epsilon", "tau", "seed", "rank_time_limit")}
    try:
        plan = parse_joint_plan(plans, instance, limits=limits)
        result = analyze(plan, instance, cp_factors=args.json and args.detail == "full", **params)
    except ValidationError as exc:
        raise CliError(_first_error(exc)) from None
    data = result.model_dump(mode="json")
    if args.json:
        _print_json(data)
    else:
        print(format_analysis(data))
    return 0


def format_analysis(data: dict) -> str:
    lines = [
        f"CC {data['cc']:.3f}   CP rank R* {data['cp_rank']} for N={data['n_agents']} agents, "
        f"T={data['horizon']} (relative error {data['relative_error']:.4f} <= epsilon {data['params']['epsilon']})",
        f"residual detections (CS > tau={data['params']['tau']}): "
        f"{len(data['residual_conflicts']) + data.get('residual_conflicts_omitted', 0)}",
    ]
    if not data.get("cp_rank_exact", True):
        lines.insert(1, f"R* {data['cp_rank']} is an upper bound: {data['cp_rank_message']}")
    if data.get("padded"):
        lines.append("padded with wait: " + ", ".join(f"{k} +{v}" for k, v in data["padded"].items()))
    if data.get("conflicts") is None:
        lines.append("no instance given: exact conflicts and task success need one (ground truth is the simulator)")
        return "\n".join(lines)
    conflicts = data["conflicts"]
    lines.append(
        f"exact conflicts: {len(conflicts)} ({data['vertex_conflicts']} vertex, {data['swap_conflicts']} swap)"
    )
    runs = _conflict_runs(conflicts)
    for kind, a, b, first, last, cell in runs[:20]:
        when = f"t={first}" if first == last else f"t={first}..{last}"
        lines.append(f"  {kind:<6} {a} x {b} at {when} cell {cell}")
    if len(runs) > 20:
        lines.append(f"  ... {len(runs) - 20} more")
    success = data["success"]
    failing = [a for a, ok in success["agents"].items() if not ok]
    lines.append(f"joint success: {success['joint']}" + (f" (tasks not done: {', '.join(failing)})" if failing else ""))
    if data.get("invalid_actions"):
        lines.append(f"invalid actions: {len(data['invalid_actions'])}")
    det = data.get("detector") or {}
    if det:
        lines.append(
            "residual detector vs exact conflicts: "
            + ", ".join(
                f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                for k, v in det.items()
                if not isinstance(v, (list, dict))
            )
        )
    return "\n".join(lines)


def _conflict_runs(conflicts: list[dict]) -> list[tuple]:
    """Conflicts of one pair in one cell at consecutive timesteps, folded into one line each."""
    runs: list[list] = []
    open_runs: dict[tuple, list] = {}
    for c in conflicts:
        key = (c["kind"], *c["agents"], tuple(c["cell"]))
        run = open_runs.get(key)
        if run is not None and run[4] == c["t"] - 1:
            run[4] = c["t"]
        else:
            run = [c["kind"], *c["agents"], c["t"], c["t"], list(c["cell"])]
            open_runs[key] = run
            runs.append(run)
    return [tuple(r) for r in runs]


def cmd_preset(args) -> int:
    from app.core.instances import preset

    _print_json(preset(args.name, args.seed).to_json(), indent=2)
    return 0


def cmd_import_movingai(args) -> int:
    from app.core.instances import load_movingai

    instance = load_movingai(
        args.map, args.scen, args.agents, horizon=args.horizon, pickups=args.pickups, seed=args.seed, limits=_limits()
    )
    _print_json(instance.to_json(), indent=2)
    return 0


def _solve_config(args):
    from pydantic import ValidationError

    from app.core.models import SolveConfig

    fields = dict(
        planner=args.planner,
        method=args.method,
        max_iterations=args.iterations,
        detector=args.detector,
        repair=args.repair,
        repair_time_limit=args.repair_time_limit,
        seed=args.seed,
        noise=args.noise,
        fallback=args.fallback,
        rank_time_limit=args.rank_time_limit,
        keep_cp_factors=args.keep_cp_factors,
    )
    if args.repair_time_limit is None:
        del fields["repair_time_limit"]
    if args.no_analysis:
        fields["analysis"] = "none"
    llm = {
        "model": args.model,
        "reasoning_effort": args.reasoning_effort,
        "profile": args.profile,
        "max_total_tokens": args.max_total_tokens,
        "max_cost_usd": args.max_cost_usd,
    }
    fields["llm"] = {name: value for name, value in llm.items() if value is not None}
    try:
        config = SolveConfig(**fields)
    except ValidationError as exc:
        raise CliError(_first_error(exc)) from None
    return _with_profile(config)


def _with_profile(config):
    """The config with the planner kind its profile gives; a bad profile is a CliError naming it."""
    from app.llm.profiles import ProfileError, check_solve_profile

    try:
        return config.model_copy(update={"planner": check_solve_profile(config.planner, config.llm.profile)})
    except KeyError as exc:
        raise CliError(f"--profile: {exc.args[0]}") from None
    except (ProfileError, ValueError) as exc:
        raise CliError(str(exc)) from None


def _first_error(exc) -> str:
    """A pydantic ValidationError as one line: the field and what is wrong with it."""
    err = exc.errors()[0]
    return f"{'.'.join(str(p) for p in err['loc'])}: {err['msg']}"


def cmd_solve(args) -> int:
    from app.api_models import result_document
    from app.core.domain import parse_instance
    from app.core.instances import preset
    from app.core.loop.refine import analyse_final
    from app.core.plan_text import COMPACT_PLANS_ABOVE

    if bool(args.file) == bool(args.preset):
        raise CliError("give either an instance FILE or --preset NAME")
    instance = preset(args.preset, args.seed) if args.preset else parse_instance(read_json(args.file), limits=_limits())
    config = _solve_config(args)
    if config.planner == "builtin":  # the openai SDK takes seconds to import: not loaded when no LLM is asked
        from app.core.loop.refine import solve as run
    else:
        from app.llm.planner import solve_with_planner
        from app.llm.profiles import read_environment

        run = partial(solve_with_planner, llm_environment=read_environment())

    def progress(record) -> None:
        print(
            f"iteration {record.index}/{config.max_iterations}: {record.n_conflicts} exact conflicts "
            f"({record.n_vertex} vertex, {record.n_swap} swap), {_cc_text(record.analysis)}",
            file=sys.stderr,
            flush=True,
        )

    print(
        f"solving {instance.name}: {len(instance.agents)} agents, {instance.grid.width}x{instance.grid.height}, "
        f"T={instance.horizon}{' (soft)' if instance.horizon_soft else ''}, planner {config.planner}, "
        f"method {config.method}",
        file=sys.stderr,
        flush=True,
    )
    with_pickups = next((a.id for a in instance.agents if a.pickups), None)
    if args.export_lacam and with_pickups:
        raise CliError(f"--export-lacam: lacam3's format has no pickups, and agent '{with_pickups}' has some")
    result = asyncio.run(run(instance, config, progress=progress))
    if args.json:
        print(_plans_line(result), file=sys.stderr, flush=True)
    else:
        print(format_solve(result), flush=True)
    if result.analysis_status == "pending":
        print(f"analysing the final plans (CP rank search, at most {config.rank_time_limit:g} s)", file=sys.stderr)
        result = asyncio.run(analyse_final(result))
    if args.json:
        import orjson

        started = time.perf_counter()
        steps = sum(map(len, result.final_plans.values()))
        above = COMPACT_PLANS_ABOVE if args.compact_above is None else args.compact_above
        document = result_document(result, args.detail, compact=steps > above)
        del document["timings"]  # written last, with the time this encoding takes
        body = orjson.dumps(document)
        timings = {**result.timings, "encode": time.perf_counter() - started}
        sys.stdout.write((body[:-1] + b',"timings":' + orjson.dumps(timings) + b"}\n").decode())
    else:
        print(format_final_analysis(result))
    if args.export_lacam:
        from app.core.lacam_result import lacam_result

        try:
            Path(args.export_lacam).write_text(lacam_result(instance, result.final_plans, seed=config.seed))
        except OSError as exc:
            raise CliError(f"--export-lacam: cannot write {args.export_lacam} ({exc.strerror or exc})") from None
        print(f"lacam3 result written to {args.export_lacam}", file=sys.stderr)
    return EXIT_OK if result.success else EXIT_FELL_SHORT


def _cc_text(analysis) -> str:
    if analysis.cp_search == "skipped":
        return "CC not computed here (the CP rank search follows the plans, or was left out)"
    bound = "" if analysis.cp_rank_exact else " (R* an upper bound: budget used up)"
    detections = len(analysis.residual_conflicts) + analysis.residual_conflicts_omitted
    return f"{detections} residual detections, CC {analysis.cc:.2f}{bound}"


def _plans_line(result) -> str:
    return (
        f"plans: {len(result.final_conflicts)} exact conflicts, success {result.success}, "
        f"sum of costs {result.sum_of_costs}, makespan {result.makespan} "
        f"(after {result.timings.get('plans_out', 0.0):.1f} s)"
    )


def format_final_analysis(result) -> str:
    """The final plans' CP analysis, printed after the plans' result."""
    a = result.final_analysis
    if result.analysis_status == "skipped" or a.cp_rank is None:
        return (
            f"analysis {result.analysis_status}: {result.analysis_message or a.cp_rank_message or 'no CP rank search'}"
        )
    line = f"analysis {result.analysis_status}: CC {a.cc:.3g}, R* {'=' if a.cp_rank_exact else '<='} {a.cp_rank}"
    return line if a.cp_rank_exact else f"{line} ({a.cp_rank_message})"


def format_solve(result) -> str:
    from app.api_models import solve_usage

    usage = solve_usage(result)
    state = "CONVERGED" if result.converged else ("REPAIRED" if result.repaired else "NOT CONVERGED")
    if usage.planner_fallbacks:  # never a bare CONVERGED over plans the planner did not make
        state += f" WITH FALLBACK PLANS ({usage.planner_fallbacks} of {usage.planner_calls} plans from the fallback)"
    lines = [
        f"{state}: {len(result.final_conflicts)} exact conflicts in the final plan, "
        f"success {result.success}, sum of costs {result.sum_of_costs}, makespan {result.makespan}",
        f"iterations run: {len(result.iterations)}, best iteration {result.best_iteration}",
    ]
    success = result.final_analysis.success
    failing = [a for a, ok in success.agents.items() if not ok] if success is not None else []
    if failing:  # of the final plans, repaired or not
        lines.append(f"tasks not done: {_agent_list(failing)}")
    calls = [c for record in result.iterations for c in record.planner_calls]
    llm_calls = [c for c in calls if c.profile is not None]
    if llm_calls:
        lines.append(_usage_line(llm_calls))
    if result.loop_stopped and result.loop_stopped.startswith(("max_total_tokens", "max_cost_usd")):
        lines.append(f"loop stopped at a spending cap: {result.loop_stopped}")
    if usage.planner_errors:
        kinds = ", ".join(f"{kind} {count}" for kind, count in usage.planner_errors.items())
        lines.append(f"planner errors (calls by kind): {kinds}; see the calls' errors with --json")
    if result.repair is not None and result.repair.method != "none":
        r = result.repair
        lines.append(
            f"repair {r.method}: solved {r.solved}, changed {_agent_list(r.changed_agents)}, "
            f"sum of costs {r.sum_of_costs_before} -> {r.sum_of_costs_after}"
        )
        if not r.fits_horizon:
            steps = max(len(row) for row in result.final_plans.values())
            lines.append(
                f"the horizon is soft: the plans take {steps} steps, more than its {result.instance['horizon']}"
            )
        if not r.solved and r.message:  # why: the horizon too short, the time limit, ...
            lines.append(f"repair notes: {r.message}")
    lines.append("final plans (a run of the same action as 'action xN'):")
    for agent_id, actions in result.final_plans.items():
        lines.append(f"  {agent_id}: {' '.join(_runs(actions))}")
    return "\n".join(lines)


def _usage_line(calls) -> str:
    from app.core.models import total_cost

    cost = total_cost(c.cost_usd for c in calls)
    profiles = ", ".join(sorted({c.profile for c in calls}))
    return (
        f"LLM usage (profile {profiles}): {len(calls)} calls, {sum(c.prompt_tokens or 0 for c in calls)} prompt + "
        f"{sum(c.completion_tokens or 0 for c in calls)} completion tokens, "
        f"cost {'unknown (no prices)' if cost is None else f'${cost:.6f}'}"
    )


_LISTED_AGENTS = 20  # a longer list of changed agents is cut: --json has all of them


def _agent_list(ids: list[str]) -> str:
    if not ids:
        return "nothing"
    if len(ids) <= _LISTED_AGENTS:
        return ", ".join(ids)
    return f"{len(ids)} agents ({', '.join(ids[:_LISTED_AGENTS])}, ...)"


def _runs(actions: list[str]) -> list[str]:
    """The actions with each run of one action (three or more) written once with its length."""
    out: list[str] = []
    k = 0
    while k < len(actions):
        end = k
        while end < len(actions) and actions[end] == actions[k]:
            end += 1
        out += [f"{actions[k]} x{end - k}"] if end - k >= 3 else actions[k:end]
        k = end
    return out


def cmd_serve(args) -> int:
    from app.service.db import DatabaseNotReady
    from app.service.lock import DatabaseInUse, DatabaseLock
    from app.service.settings import Settings

    settings = Settings()
    _check_profiles()
    try:
        lock = None if settings.distributed else DatabaseLock.for_url(settings.database_url)
        if lock is not None:  # before the application is loaded: a second server answers at once
            lock.acquire()
        from app.service.server import run_server

        run_server(host=args.host, port=args.port, settings=settings, database_lock=lock)
    except (DatabaseInUse, DatabaseNotReady) as exc:
        raise CliError(str(exc)) from None
    return 0


def cmd_worker(args) -> int:
    from app.service.settings import Settings

    settings = Settings()
    _check_profiles()
    if not settings.distributed:
        raise CliError(
            "the worker needs a PostgreSQL database: set TENSORCOORD_DATABASE_URL=postgresql+psycopg://"
            "user:password@host/dbname (with SQLite, `tensor-coord serve` runs the jobs itself)"
        )
    if args.concurrency is not None and not 1 <= args.concurrency <= 256:
        raise CliError("--concurrency: give a number from 1 to 256")
    from app.service.db import DatabaseNotReady, check_schema
    from app.service.queue import run_worker

    try:
        check_schema(settings.database_url)
    except DatabaseNotReady as exc:
        raise CliError(str(exc)) from None
    from app.service.logs import configure_logging

    configure_logging(settings.log_level, settings.log_format)
    asyncio.run(run_worker(settings, args.concurrency or settings.max_concurrent_jobs))
    return 0


def _check_profiles() -> None:
    """A bad TENSORCOORD_LLM_PROFILES file stops the start with one line naming the file, profile and field."""
    from app.llm.profiles import ProfileError, load_profiles

    try:
        load_profiles()
    except ProfileError as exc:
        raise CliError(str(exc)) from None


def cmd_db_upgrade(args) -> int:
    from app.service.db import upgrade_database
    from app.service.settings import Settings

    upgrade_database(args.url or Settings().database_url)
    print("database is up to date")
    return 0


def cmd_llm_cache(args) -> int:
    from app.service.answers import DatabaseAnswerStore
    from app.service.db import (
        DatabaseNotReady,
        check_schema,
        is_postgresql,
        make_engine,
        normalize_url,
        upgrade_database,
    )
    from app.service.settings import Settings

    url = normalize_url(args.url) if args.url else Settings().database_url
    try:
        check_schema(url) if is_postgresql(url) else upgrade_database(url)
    except DatabaseNotReady as exc:
        raise CliError(str(exc)) from None
    engine = make_engine(url)
    try:
        store = DatabaseAnswerStore(engine)
        if args.cache_command == "export":
            with contextlib.nullcontext(sys.stdout) if args.file == "-" else open(args.file, "w") as out:
                count = 0
                for line in store.export_lines():
                    out.write(line + "\n")
                    count += 1
            print(f"exported {count} recorded answers", file=sys.stderr)
        else:
            lines = sys.stdin if args.file == "-" else Path(args.file).read_text(encoding="utf-8").splitlines()
            count = store.import_lines(lines)
            print(f"imported {count} recorded answers", file=sys.stderr)
    finally:
        engine.dispose()
    return 0


def cmd_bench_movingai(args) -> int:
    from app.core.domain import DomainError
    from app.core.instances import MOVINGAI_MAPS
    from app.experiments import MOVINGAI_TIME_LIMIT, PYMAPF_INSTALL, run_movingai_bench

    try:
        import pymapf  # noqa: F401
    except ImportError:
        print(f"error: the baseline needs pymapf: {PYMAPF_INSTALL}", file=sys.stderr)
        return 2
    unknown = [m for m in args.maps or () if m not in MOVINGAI_MAPS]
    if unknown:
        print(
            f"error: --maps: '{unknown[0]}' is not a shipped map (known: {', '.join(MOVINGAI_MAPS)})", file=sys.stderr
        )
        return 2
    for map_file, scen_file in args.pair:
        for path in (map_file, scen_file):
            if not Path(path).is_file():
                print(f"error: --pair: {path}: no such file", file=sys.stderr)
                return 2
    if args.lacam3 and not Path(args.lacam3).is_file():
        print(f"error: --lacam3: {args.lacam3}: no such file", file=sys.stderr)
        return 2
    try:
        run_movingai_bench(
            maps=tuple(args.maps) if args.maps else None,
            pairs=tuple((Path(m), Path(s)) for m, s in args.pair),
            lacam3=Path(args.lacam3) if args.lacam3 else None,
            counts=tuple(args.agents) if args.agents else None,
            time_limit=args.time_limit or MOVINGAI_TIME_LIMIT,
            out_dir=Path(args.out),
        )
    except DomainError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def cmd_bench_paper(args) -> int:
    from app.core.models import LLMSettings, SolveConfig
    from app.experiments import run_paper_experiments

    for profile in args.profile or []:  # every name checked before the first run
        _with_profile(SolveConfig(planner=args.planner, llm=LLMSettings(profile=profile)))
    for profile in args.profile or [None]:
        run_paper_experiments(
            planner=args.planner, seeds=args.seeds, noise=args.noise, out_dir=Path(args.out), profile=profile
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
