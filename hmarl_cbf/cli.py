"""The ``hmarl`` command line.

Subcommands: ``verify-install`` (what is installed and working), ``bench qp`` (QP solver
benchmark against qpth / cvxpylayers / proxsuite), ``demo`` (the main job; until the trainer
lands it runs the quick QP benchmark and the safety-filter example).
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
