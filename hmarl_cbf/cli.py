"""The ``hmarl`` command line.

Subcommands: ``verify-install`` (what is installed and working), ``bench qp`` (QP solver
benchmark against qpth / cvxpylayers / proxsuite), ``bench env`` (env throughput, raw and
with the safety layer), ``rollout`` (episodes without learning: metrics JSON, trajectories,
pictures), ``train`` / ``eval`` / ``report`` (HMARL-CBF runs), ``demo`` (the main job: train and evaluate
HMARL-CBF on ``lidar-target``, write the table, the learning curves and a rollout GIF).
"""

from __future__ import annotations

import argparse
import os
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


class _SeedsAction(argparse.Action):
    """``--seeds 0 1 2 key=value ...``: integers are seeds, ``key=value`` words that follow are
    config overrides (argparse would otherwise try to read them as seeds)."""

    def __call__(self, parser, namespace, values, option_string=None):
        seeds, extra = [], []
        for v in values:
            if "=" in v:
                extra.append(v)
                continue
            try:
                seeds.append(int(v))
            except ValueError:
                parser.error(f"--seeds expects integers, got {v!r}")
        setattr(namespace, self.dest, seeds)
        namespace.seed_overrides = extra


def _parse_env_args(pairs: list[str] | None) -> dict:
    out = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise ValueError(f"--env-arg expects key=value, got {pair!r}")
        key, value = pair.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def _cmd_bench_env(args) -> int:
    from .benchmarks.env import run_env_benchmark, run_metadrive_benchmark
    from .envs import get_env_entry

    if get_env_entry(args.env).suite == "metadrive":
        run_metadrive_benchmark(args.env, processes=args.processes, modes=args.modes, n_steps=args.steps or 100,
                                json_path=args.json, env_args=_parse_env_args(args.env_arg), repeats=args.repeats)
        return 0
    run_env_benchmark(args.env, batches=args.batches, modes=args.modes, n_steps=args.steps or 20, json_path=args.json,
                      env_args=_parse_env_args(args.env_arg), repeats=args.repeats)
    return 0


#: metrics summed over episodes (no ± std)
_TOTALS = ("violations", "violations_when_feasible", "spawned", "crashes_infeasible_qp", "crashes_spawn",
           "crashes_model_mismatch")


def _cmd_render(args) -> int:
    from .report.render import render_episode_gif, trajectory_picture
    from .report.trajectories import load_trajectories

    traj = load_trajectories(args.trajectories)
    if not (args.picture or args.gif):
        print("hmarl: error: nothing to do; pass --picture FILE.png and/or --gif FILE.gif", file=sys.stderr)
        return 2
    if args.picture:
        trajectory_picture(traj, args.picture, episode=args.episode, t=args.t, history=args.history,
                           color_by=args.color_by)
        print(f"wrote {args.picture}")
    if args.gif:
        render_episode_gif(traj, args.gif, episode=args.episode)
        print(f"wrote {args.gif}")
    return 0


def _cmd_metadrive_setup(args) -> int:
    from .envs.metadrive.assets import MetaDriveMissingError, prepare_assets

    try:
        prepare_assets(download=not args.no_download, timeout_s=args.timeout)
    except MetaDriveMissingError as err:
        print(f"hmarl: error: {err}", file=sys.stderr)
        return 2
    return 0


def _cmd_rollout(args) -> int:
    import json
    from pathlib import Path

    from .rollout import run_episodes

    keep = bool(args.trajectories or args.gif or args.picture or args.failures)
    result = run_episodes(args.env, policy=args.policy, episodes=args.episodes, seed=args.seed,
                          env_args=_parse_env_args(args.env_arg), batch=args.batch, keep_trajectories=keep,
                          video=bool(args.gif))
    m = result.metrics
    task = (["success_rate", "crash_rate", "out_of_road_rate", "timeout_rate", "success_weighted_time",
             "success_weighted_energy", "spawned", "crashes_infeasible_qp", "crashes_spawn", "crashes_model_mismatch"]
            if "crash_rate" in m else
            ["safety_rate", "safety_rate_exact", "success_rate", "success_rate_exact", "reward"])
    keys = task + ["min_barrier", "violations", "violations_when_feasible", "qp_infeasible_rate", "qp_relaxed_rate",
                   "qp_fallback_rate", "mean_slack", "qp_solve_ms", "sps", "agent_sps"]
    print(f"{args.env}, {args.episodes} episodes, policy {args.policy}, seed {args.seed}")
    for k in keys:
        std = result.std.get(k)
        print(f"  {k:<26} {m[k]:>12.4f}" + (f" ± {std:.4f}" if std is not None and k not in _TOTALS else ""))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result.to_json(), indent=2))
        print(f"wrote {args.json}")
    _write_media(result, args)
    return 0


def _cmd_train(args) -> int:
    from .config import load_config
    from .train import train

    if args.resume:
        metrics = train(run_dir=args.resume, resume=True)
        print(f"resumed and finished {args.resume}: reward {metrics['reward']:.4f}, "
              f"success_rate {metrics['success_rate']:.3f}, safety_rate_exact {metrics['safety_rate_exact']:.3f}")
        return 0
    overrides = list(args.overrides or []) + list(getattr(args, "seed_overrides", []))
    if args.env:
        overrides.append(f"env={args.env}")
    if args.algo:
        overrides.append(f"algo={args.algo}")
    if args.init_low_level:
        overrides.append(f"init_low_level={args.init_low_level}")
    if args.freeze_low_level:
        overrides.append("freeze_low_level=true")
    for kv in args.env_arg or []:
        overrides.append(f"env_args.{kv}")
    seeds = args.seeds or [None]
    for seed in seeds:
        over = overrides + ([f"seed={seed}"] if seed is not None else [])
        cfg = load_config(args.config, over)
        run_dir = args.run_dir or f"runs/{cfg.env}_{cfg.algo}"
        if len(seeds) > 1 or seed is not None:
            run_dir = f"{run_dir}/seed_{cfg.seed}"
        metrics = train(cfg, run_dir)
        print(f"{run_dir}: reward {metrics['reward']:.4f}, success_rate {metrics['success_rate']:.3f}, "
              f"safety_rate_exact {metrics['safety_rate_exact']:.3f}")
    return 0


def _cmd_sweep(args) -> int:
    from .sweep import SweepSpec, run_sweep

    if args.resume:
        trials = run_sweep(None, args.resume, resume=True, address=args.ray_address or "")
        out = args.resume
    else:
        if not args.env or not args.out:
            raise ValueError("hmarl sweep needs --env E [E ...] and --out DIR (or --resume DIR)")
        overrides = list(args.overrides or []) + [f"env_args.{kv}" for kv in args.env_arg or []]
        spec = SweepSpec(envs=args.env, algos=args.algo, seeds=args.seeds, overrides=overrides,
                         config=args.config or "")
        trials = run_sweep(spec, args.out, address=args.ray_address or "")
        out = args.out
    done = sum(t["status"] == "done" for t in trials)
    print(f"{out}: {done} of {len(trials)} trials done (hmarl report {out}/*/seed_*)")
    return 0


#: Metrics `hmarl eval` prints, where the env's suite has them (the JSON holds all).
EVAL_SUMMARY_KEYS = ("success_rate", "crash_rate", "out_of_road_rate", "safety_rate", "safety_rate_exact",
                     "reward", "min_barrier", "violations", "qp_infeasible_rate")


def _cmd_eval(args) -> int:
    from .evaluate import evaluate_run, write_json

    keep = bool(args.trajectories or args.gif or args.picture or args.failures)
    result = evaluate_run(args.run_dir, episodes=args.episodes, env_overrides=_parse_env_args(args.env_arg),
                          checkpoint=args.checkpoint, keep_trajectories=keep, seed=args.seed)
    for k in EVAL_SUMMARY_KEYS:  # each suite has its own metrics (METRICS.md)
        if k in result.metrics:
            print(f"  {k:<22} {result.metrics[k]:>10.4f}")
    if args.json:
        write_json(result, args.json)
        print(f"wrote {args.json}")
    _write_media(result, args)
    return 0


def _write_media(result, args) -> None:
    if getattr(args, "trajectories", None):
        from .report.trajectories import save_trajectories

        save_trajectories(args.trajectories, result.trajectories)
        print(f"wrote {args.trajectories}")
    if getattr(args, "gif", None) or getattr(args, "picture", None):
        from .report.render import render_episode_gif, trajectory_picture

        if args.gif:
            frames = result.trajectories.get("frames")
            if frames is not None and len(frames):  # the simulator's own renderer (MetaDrive top-down)
                from .report.render import save_frames

                save_frames(frames, args.gif)
            else:
                render_episode_gif(result.trajectories, args.gif, episode=0)
            print(f"wrote {args.gif}")
        if args.picture:
            trajectory_picture(result.trajectories, args.picture, episode=0, color_by=args.color_by)
            print(f"wrote {args.picture}")
    if getattr(args, "failures", None):
        from .report.render import failure_map

        outcomes = result.info.get("outcomes")
        if not outcomes:
            raise SystemExit(f"--failures maps the driving suite's vehicle outcomes; {result.config['env']} has none")
        failure_map(result.trajectories, outcomes, args.failures)
        print(f"wrote {args.failures}")


def _cmd_report(args) -> int:
    import shlex

    from .report.tables import write_report

    if args.layout == "table1" and (args.rollouts or args.uniform or args.doc):
        raise ValueError("--layout table1 takes run directories and rollout JSON files only (no --rollouts, "
                         "--uniform or --doc: pass `hmarl rollout --json` files for the rules / uniform columns)")
    if args.rollouts:
        from pathlib import Path

        from .report.tables import rollout_table

        table = rollout_table(args.run_dirs)
        print(table)
        if args.out:
            Path(args.out).mkdir(parents=True, exist_ok=True)
            (Path(args.out) / "rollouts.md").write_text(table)
            print(f"wrote {Path(args.out) / 'rollouts.md'}")
        return 0
    if args.layout == "table1":
        from .report.table1 import write_table1

        rollouts = [p for p in args.run_dirs if p.endswith(".json")]
        paths = write_table1([p for p in args.run_dirs if not p.endswith(".json")], rollouts, args.out)
        print(open(paths["markdown"]).read())
        for v in paths.values():
            print(f"wrote {v}")
        return 0
    command = "hmarl " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if args.doc else None
    paths = write_report(args.run_dirs, args.out, uniform=args.uniform, doc=args.doc, command=args.command or command)
    print(open(paths["markdown"]).read())
    for v in paths.values():
        print(f"wrote {v}")
    return 0


def _cmd_demo(args) -> int:
    import json
    from pathlib import Path

    from .config import load_config
    from .evaluate import evaluate_run
    from .report.render import render_episode_gif, trajectory_picture
    from .report.tables import write_report
    from .rollout import run_episodes
    from .train import latest_checkpoint, train

    out = Path(args.out)
    config = Path(__file__).parent / "configs" / "demo.yaml"
    cfg = load_config(config, args.overrides)
    resume = (out / "config.yaml").exists() and latest_checkpoint(out) is not None
    print(f"== training HMARL-CBF on {cfg.env} ({cfg.env_args}), {cfg.total_env_steps} env steps -> {out}/ ==")
    trained = train(None if resume else cfg, out, resume=resume)
    print("\n== uniformly random skills on the same evaluation seeds ==")
    uniform = run_episodes(cfg.env, episodes=cfg.eval_episodes, seed=cfg.eval_seed, env_args=cfg.env_args)
    (out / "uniform.json").write_text(json.dumps(uniform.to_json(), indent=2))
    paths = write_report([str(out)], out / "report", baselines={"uniform skills": uniform.metrics})
    shown = evaluate_run(out, episodes=1, keep_trajectories=True)
    render_episode_gif(shown.trajectories, out / "rollout.gif")
    trajectory_picture(shown.trajectories, out / "trajectory.png")
    print(Path(paths["markdown"]).read_text())
    better = trained["reward"] > uniform.metrics["reward"]
    print(f"trained reward {trained['reward']:.4f} vs uniform {uniform.metrics['reward']:.4f} "
          f"({'better' if better else 'NOT better'}); safety_rate_exact {trained['safety_rate_exact']:.4f}")
    print(f"\nresults: {out}/eval.json (METRICS.md names), {out}/uniform.json, {paths['markdown']}, "
          f"{paths['latex']}, {paths['curves']}, {paths['scatter']}, {out}/rollout.gif, {out}/trajectory.png; "
          f"TensorBoard: tensorboard --logdir {out}/tb")
    return 0


def _add_color_by(p: argparse.ArgumentParser) -> None:
    p.add_argument("--color-by", choices=["agent", "skill"], default="agent",
                   help="the picture's trails in each agent's own hue, or in the hue of the skill it ran at each step")


def _add_output_args(p: argparse.ArgumentParser) -> None:
    """The outputs of an episode-running command (written by :func:`_write_media` and ``--json``)."""
    p.add_argument("--json", help="write the metrics (METRICS.md names) to this JSON file")
    p.add_argument("--trajectories", help="write the trajectories to this .npz file")
    p.add_argument("--gif", help="write episode 0 as an animated GIF")
    p.add_argument("--picture", help="write the trajectory picture of episode 0 (PNG)")
    _add_color_by(p)
    p.add_argument("--failures", help="driving suite: write a map of where each vehicle failed, all episodes (PNG)")


RAY_ADDRESS_HELP = ("with --env-arg backend=ray: the Ray cluster to join (auto: the one this machine belongs to; "
                    "default: a local Ray with this machine's cores)")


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
    p.add_argument("--steps", type=int, help="timed steps per block (default 20; MetaDrive: 100)")
    p.add_argument("--processes", type=int, nargs="+", default=[1, 2],
                   help="MetaDrive only: worker processes (one env each) to measure")
    p.add_argument("--repeats", type=int, default=3,
                   help="timed blocks per configuration (the best is kept; MetaDrive: all are timed)")
    p.add_argument("--env-arg", action="append", metavar="KEY=VALUE", help="env argument (repeatable)")
    p.add_argument("--ray-address", metavar="ADDRESS", help=RAY_ADDRESS_HELP)
    p.set_defaults(fn=_cmd_bench_env)

    p = sub.add_parser("render", help="pictures / videos from an exported trajectory file (.npz)")
    p.add_argument("trajectories", help="a file written by `hmarl rollout --trajectories` or `hmarl eval`")
    p.add_argument("--picture", help="the paper's fading-trail picture (PNG)")
    p.add_argument("--gif", help="an animation of the episode (GIF; .mp4 needs ffmpeg)")
    p.add_argument("--episode", type=int, default=0)
    p.add_argument("--t", type=int, help="last step of the trail (default: the episode's end)")
    p.add_argument("--history", type=int, default=10, help="steps of trail")
    _add_color_by(p)
    p.set_defaults(fn=_cmd_render)

    p = sub.add_parser("metadrive-setup", help="prepare MetaDrive: its real assets, or else the physics-only mode")
    p.add_argument("--no-download", action="store_true", help="do not try to download; prepare physics-only mode")
    p.add_argument("--timeout", type=float, default=20.0, help="network timeout of the download [s]")
    p.set_defaults(fn=_cmd_metadrive_setup)

    p = sub.add_parser("rollout", help="episodes without learning: metrics, trajectories, pictures")
    p.add_argument("--env", required=True, help="registered env name")
    p.add_argument("--policy", default="uniform",
                   help="uniform (random skills, default QP parameters), rules (rule-based skills, MetaDrive), "
                        "metadrive-idm (MetaDrive's IDM drives, no skills or CBF)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch", type=int, default=256, help="episodes run in parallel")
    p.add_argument("--env-arg", action="append", metavar="KEY=VALUE", help="env argument (repeatable)")
    p.add_argument("--ray-address", metavar="ADDRESS", help=RAY_ADDRESS_HELP)
    _add_output_args(p)
    p.set_defaults(fn=_cmd_rollout)

    p = sub.add_parser("sweep", help="a grid of runs (env × algo × seed) as Ray Tune trials, one run directory each")
    p.add_argument("--env", nargs="+", help="registered env names")
    p.add_argument("--algo", nargs="+", default=["hmarl-cbf"], help="registered algorithms (default hmarl-cbf)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0], help="seeds (default 0)")
    p.add_argument("--config", help="YAML config file every trial starts from")
    p.add_argument("--out", help="the sweep's folder: OUT/<env>_<algo>/seed_<s>/ per trial, OUT/sweep.json")
    p.add_argument("--env-arg", action="append", metavar="KEY=VALUE", help="env argument of every trial (repeatable)")
    p.add_argument("--ray-address", metavar="ADDRESS", help="the Ray cluster to run the trials on (auto: the one "
                   "this machine belongs to; default: a local Ray with this machine's cores)")
    p.add_argument("--resume", metavar="OUT", help="continue the sweep in OUT: finished trials are kept, the others "
                   "resume from their last checkpoints")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides of every trial")
    p.set_defaults(fn=_cmd_sweep)

    p = sub.add_parser("train", help="train a run (writes a run directory; --resume continues one)")
    p.add_argument("--env", help="registered env name (default: the config's, lidar-target)")
    p.add_argument("--algo", help="registered algorithm (default hmarl-cbf)")
    p.add_argument("--config", help="YAML config file (defaults <- file <- overrides)")
    p.add_argument("--run-dir", help="run directory (default runs/<env>_<algo>[/seed_S])")
    p.add_argument("--seeds", nargs="+", action=_SeedsAction, help="train one run per seed")
    p.add_argument("--env-arg", action="append", metavar="KEY=VALUE", help="env argument (repeatable)")
    p.add_argument("--ray-address", metavar="ADDRESS", help=RAY_ADDRESS_HELP)
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR from its last checkpoint")
    p.add_argument("--init-low-level", metavar="RUN_DIR", help="skill transfer: start from RUN_DIR's low level "
                   "(config init_low_level)")
    p.add_argument("--freeze-low-level", action="store_true", help="do not train the low level "
                   "(config freeze_low_level)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides, e.g. ppo.lr_high=1e-3")
    p.set_defaults(fn=_cmd_train)

    p = sub.add_parser("eval", help="evaluate a run directory's checkpoint (its evaluation seeds, or --seed)")
    p.add_argument("run_dir")
    p.add_argument("--episodes", type=int, help="episodes (default: the run's eval_episodes)")
    p.add_argument("--seed", type=int, help="evaluate on the episodes of this seed (default: the run's eval_seed)")
    p.add_argument("--checkpoint", choices=["best", "last"], default="best")
    p.add_argument("--env-arg", action="append", metavar="KEY=VALUE", help="env override (generalisation tests)")
    p.add_argument("--ray-address", metavar="ADDRESS", help=RAY_ADDRESS_HELP)
    _add_output_args(p)
    p.set_defaults(fn=_cmd_eval)

    p = sub.add_parser("report", help="tables (mean ± std over seeds, Markdown + LaTeX) and plots of runs")
    p.add_argument("run_dirs", nargs="+", help="run directories (with --rollouts: rollout JSON files; with "
                   "--layout table1 also rollout JSON files, as extra columns)")
    p.add_argument("--layout", choices=["runs", "table1"], default="runs",
                   help="runs: one row per (env, algo, variant); table1: the paper's Table 1 for the MetaDrive "
                        "scenarios (rows scenario × metric, columns the variants, then the rollouts' policies)")
    p.add_argument("--rollouts", action="store_true",
                   help="tabulate driving-suite `hmarl rollout --json` files instead (paper's uniform ablation beside)")
    p.add_argument("--out", default="results/report", help="output directory")
    p.add_argument("--uniform", action="store_true", help="add uniformly-random-skill rows (same eval episodes)")
    p.add_argument("--doc", help="also write a Markdown document (table, plots, runs, the command)")
    p.add_argument("--command", help="the command to print in --doc as how to reproduce")
    p.set_defaults(fn=_cmd_report)

    p = sub.add_parser("demo", help="the main job: train + evaluate HMARL-CBF on lidar-target, table and plots")
    p.add_argument("--out", default="runs/demo", help="run directory (an existing one is resumed / re-reported)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides of the demo config")
    p.set_defaults(fn=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    from .envs.metadrive.pool import WorkerError
    from .envs.metadrive.ray_pool import RAY_ADDRESS_VARIABLE

    args = build_parser().parse_args(argv)
    if getattr(args, "ray_address", None):  # read by the Ray backend (not stored in a run's config)
        os.environ[RAY_ADDRESS_VARIABLE] = args.ray_address
    try:
        return args.fn(args)
    except (ValueError, KeyError, FileNotFoundError, FileExistsError) as err:
        print(f"hmarl: error: {err}", file=sys.stderr)
        return 2
    except WorkerError as err:  # a MetaDrive worker died or raised: what happened, and the error's own line
        lines = [line.strip() for line in str(err).splitlines() if line.strip()]
        print(f"hmarl: error: {' '.join(lines[:1] + lines[1:][-1:])}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
