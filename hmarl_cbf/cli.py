"""The ``hmarl`` command line.

Subcommands: ``verify-install`` (what is installed and working), ``bench qp`` (QP solver
benchmark against qpth / cvxpylayers / proxsuite), ``bench env`` (env throughput, raw and
with the safety layer), ``rollout`` (episodes without learning: metrics JSON, trajectories,
pictures), ``demo`` (the main job; until the trainer lands it runs the quick QP benchmark
and the safety-filter example).
"""

from __future__ import annotations

import argparse
import sys


def _cmd_verify_install(args) -> int:
    from .verify import verify_install

    return 0 if verify_install() else 1


def _cmd_bench_qp(args) -> int:
    from .benchmarks.qp import run_qp_benchmark

    if args.methods:
        from .benchmarks.qp import run_method_crossover

        if args.markdown or args.quick or args.batches or args.solvers:
            raise ValueError("--methods times solve_qp's own methods; it takes only --json and --repeats")
        run_method_crossover(json_path=args.json, repeats=args.repeats)
        return 0
    kw = {}
    if args.batches:
        kw["batches"] = args.batches
    if args.solvers:
        kw["solvers"] = args.solvers
    result = run_qp_benchmark(json_path=args.json, quick=args.quick, repeats=args.repeats, **kw)
    if args.json:
        print(f"wrote {args.json}")
    if args.markdown:
        from pathlib import Path

        from .benchmarks.qp import markdown_table

        Path(args.markdown).write_text(markdown_table(result) + "\n")
        print(f"wrote {args.markdown}")
    return 0


def _parse_env_args(pairs: list[str] | None) -> dict:
    out = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise ValueError(f"--env-arg expects key=value, got {pair!r}")
        key, value = pair.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def _cmd_bench_env(args) -> int:
    from .benchmarks.env import run_env_benchmark

    run_env_benchmark(args.env, batches=args.batches, modes=args.modes, n_steps=args.steps, json_path=args.json,
                      env_args=_parse_env_args(args.env_arg), repeats=args.repeats)
    return 0


def _cmd_rollout(args) -> int:
    import json
    from pathlib import Path

    from .rollout import run_episodes

    keep = bool(args.trajectories or args.gif or args.picture)
    result = run_episodes(args.env, policy=args.policy, episodes=args.episodes, seed=args.seed,
                          env_args=_parse_env_args(args.env_arg), batch=args.batch, keep_trajectories=keep)
    m = result.metrics
    keys = ["safety_rate", "safety_rate_exact", "success_rate", "success_rate_exact", "reward", "min_barrier",
            "violations", "violations_when_feasible", "qp_infeasible_rate", "qp_relaxed_rate",
            "qp_fallback_rate", "mean_slack", "qp_solve_ms", "sps", "agent_sps"]
    print(f"{args.env}, {args.episodes} episodes, policy {args.policy}, seed {args.seed}")
    for k in keys:
        std = result.std.get(k)
        print(f"  {k:<26} {m[k]:>12.4f}" + (f" ± {std:.4f}" if std is not None and k not in
                                               ("violations", "violations_when_feasible") else ""))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result.to_json(), indent=2))
        print(f"wrote {args.json}")
    if args.trajectories:
        from .report.trajectories import save_trajectories

        save_trajectories(args.trajectories, result.trajectories)
        print(f"wrote {args.trajectories}")
    if args.gif or args.picture:
        from .report.render import render_episode_gif, trajectory_picture

        if args.gif:
            render_episode_gif(result.trajectories, args.gif, episode=0)
            print(f"wrote {args.gif}")
        if args.picture:
            trajectory_picture(result.trajectories, args.picture, episode=0)
            print(f"wrote {args.picture}")
    return 0


def _cmd_demo(args) -> int:
    from .examples.safety_filter import run_safety_filter_example

    out = args.out
    print("== safety filter example (double integrators, CBF-QP) ==")
    run_safety_filter_example(out_dir=out)
    if not args.skip_bench:
        from .benchmarks.qp import run_qp_benchmark

        print("\n== QP benchmark (quick) ==")
        run_qp_benchmark(json_path=f"{out}/bench_qp_quick.json", quick=True)
    print(f"\nresults are in {out}/")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="hmarl", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("verify-install", help="report what is installed and working")
    p.set_defaults(fn=_cmd_verify_install)

    bench = sub.add_parser("bench", help="benchmarks that write JSON")
    bench_sub = bench.add_subparsers(dest="target", required=True)
    p = bench_sub.add_parser("qp", help="QP solver vs qpth, cvxpylayers, proxsuite")
    p.add_argument("--json", help="write the records to this JSON file")
    p.add_argument("--markdown", help="also write the forward+backward table as Markdown")
    p.add_argument("--quick", action="store_true", help="only B=1024, n=2, m=8")
    p.add_argument("--methods", action="store_true",
                   help="instead: time each solve_qp method (the crossovers behind method='auto')")
    p.add_argument("--repeats", type=int, default=5, help="timed repeats per configuration")
    p.add_argument("--batches", type=int, nargs="+", help="batch sizes (default 64 1024 8192)")
    p.add_argument("--solvers", nargs="+", help="subset of: hmarl qpth cvxpylayers proxsuite")
    p.set_defaults(fn=_cmd_bench_qp)

    p = bench_sub.add_parser("env", help="env steps/s, raw and with the safety layer")
    p.add_argument("--env", default="lidar-target", help="registered env name")
    p.add_argument("--json", help="write the records to this JSON file")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024], help="batch sizes")
    p.add_argument("--modes", nargs="+", default=["raw", "safety"], choices=["raw", "safety"])
    p.add_argument("--steps", type=int, default=20, help="timed steps per block")
    p.add_argument("--repeats", type=int, default=3, help="timed blocks per configuration (the best is kept)")
    p.add_argument("--env-arg", action="append", metavar="KEY=VALUE", help="env argument (repeatable)")
    p.set_defaults(fn=_cmd_bench_env)

    p = sub.add_parser("rollout", help="episodes without learning: metrics, trajectories, pictures")
    p.add_argument("--env", required=True, help="registered env name")
    p.add_argument("--policy", default="uniform", help="skill policy (uniform: random skills, default QP)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=256, help="episodes run in parallel")
    p.add_argument("--env-arg", action="append", metavar="KEY=VALUE", help="env argument (repeatable)")
    p.add_argument("--json", help="write the metrics (METRICS.md names) to this JSON file")
    p.add_argument("--trajectories", help="write the trajectories to this .npz file")
    p.add_argument("--gif", help="write episode 0 as an animated GIF")
    p.add_argument("--picture", help="write the trajectory picture of episode 0 (PNG)")
    p.set_defaults(fn=_cmd_rollout)

    p = sub.add_parser("demo", help="the main job on the embedded default")
    p.add_argument("--out", default="results/demo", help="output directory")
    p.add_argument("--skip-bench", action="store_true", help="skip the QP benchmark")
    p.set_defaults(fn=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.fn(args)
    except (ValueError, KeyError, FileNotFoundError) as err:
        print(f"hmarl: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
