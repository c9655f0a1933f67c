"""The `cmarl` command.

Exit codes: 0 success, 1 a run that failed, 2 bad usage or bad configuration (with a one-line
reason on stderr), 130 interrupted.
"""

from __future__ import annotations

import argparse
import os
import sys

from runtime.config import (ConfigError, align_log_every, default_preset, load_config,
                            parse_override)
from runtime.files import StateFileError
from runtime.transport import TransportError

EXIT_FAIL, EXIT_USAGE, EXIT_INTERRUPTED = 1, 2, 130
LAB_COMMANDS: dict = {}  # filled by lab.cli.add_commands, for every command but a role's
ROLES = ("router", "env", "topology", "agent", "status", "recorder")


class UsageError(Exception):
    pass


def _number_in(lo, hi, kind=float, low_open: bool = False):
    """An argparse type: a finite number of ``kind`` in [lo, hi] ((lo, hi] if low_open)."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {'an integer' if kind is int else 'a number'}"
                                             f", got {text!r}") from None
        import math

        if not math.isfinite(value) or not (lo < value if low_open else lo <= value) \
                or value > hi:
            raise argparse.ArgumentTypeError(
                f"must lie in {'(' if low_open else '['}{lo}, {hi}], got {text}")
        return value

    return parse


def _endpoints(text: str) -> str:
    """An argparse type: one endpoint, or several comma-separated (meshed routers)."""
    if not any(e.strip() for e in text.split(",")):
        raise argparse.ArgumentTypeError(f"must name an endpoint, got {text!r}")
    return text


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit 2, like every other usage error here
        raise UsageError(f"{self.prog}: {message}")


def _config_args(p: argparse.ArgumentParser, run: bool = True) -> None:
    p.add_argument("--preset", default=None,
                   help="tuned (the default for cournot: the method with a PID dual), paper "
                        "(the seed's settings exactly), oracle (told the LP multiplier; a "
                        "reference), mlp-tuned (tuned with the neural policy), wireless-tuned (the "
                        "default for wireless), wireless-paper")
    p.add_argument("--config", metavar="FILE", help="TOML file of config keys")
    p.add_argument("--agents", type=int, metavar="N", help="number of agents")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key (repeatable)")
    if run:
        p.add_argument("--steps", type=int, metavar="T", help="learning rounds")
        p.add_argument("--seed", type=int, metavar="S", help="root seed")
        p.add_argument("--transport", choices=("loopback", "zenoh"), help="transport")
        p.add_argument("--eval-every", type=int, metavar="E", help="rounds between exact evals")


def _load(args):
    overrides = dict(parse_override(s) for s in args.set)
    for name in ("agents", "steps", "seed", "transport", "eval_every"):
        value = getattr(args, name, None)
        if value is not None:
            overrides[name] = value
    preset = args.preset
    if preset is None:  # the chosen game's own default preset
        game = load_config("tuned", args.config, dict(overrides)).game
        preset = default_preset(game)
    return load_config(preset, args.config, align_log_every(preset, overrides))


def build_parser(lab: bool = True) -> argparse.ArgumentParser:
    """The whole command line; with ``lab`` off, without the lab's commands (a role process
    parses its own command and loads nothing of the lab)."""
    parser = _Parser(prog="cmarl", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("run", help="run the experiment and write a run directory")
    _config_args(p)
    p.add_argument("--out", metavar="DIR", help="run directory (default runs/<timestamp>)")
    p.add_argument("--quiet", action="store_true",
                   help="no progress bar, no role logs, nothing on stdout")
    p.add_argument("--print-ready", action="store_true",
                   help="over Zenoh, print the line 'cmarl: ready endpoint=E run=R dir=D' "
                        "once every role is up, even with --quiet (for scripts)")
    p.add_argument("--no-figures", action="store_true",
                   help="draw no figures at the end (`cmarl plot DIR` draws them any time)")
    p.add_argument("--secure", action="store_true",
                   help="credentials, mutual TLS and an access-controlled router for this run "
                        "(DIR/secure/); every role a client of the router (docs/security.md)")
    p.add_argument("--routers", type=_number_in(1, 8, int), default=1, metavar="R",
                   help="R Zenoh routers meshed with each other, every role connected to all "
                        "(default 1; docs/restarts.md)")
    p.add_argument("--resume", metavar="DIR",
                   help="continue the interrupted run of DIR from its last resume point, "
                        "with its config (--set may change only round_deadline, lease_ms, "
                        "token_grace; docs/restarts.md)")

    p = sub.add_parser("secure", help="write the credentials of a secure run started by hand "
                                      "or by compose")
    p.add_argument("action", choices=("init",), help="init: create them")
    p.add_argument("dir", metavar="DIR", help="directory to write (created, mode 0700)")
    p.add_argument("--run", required=True, metavar="RUN_ID", help="the run id they are for")
    p.add_argument("--max-agents", type=_number_in(1, 1024, int), default=10, metavar="M",
                   help="agent identities agent-0 .. agent-<M-1> (default 10)")
    p.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="a name or address the router is reached by, besides 127.0.0.1 and "
                        "localhost (repeatable)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="the router's tls/ endpoint (default tls/127.0.0.1:7447; repeatable)")
    p.add_argument("--mounted-at", metavar="PATH",
                   help="where the router will see DIR (a container's mount point)")

    p = sub.add_parser("bound", help="print the LP bound J* and the optimal multiplier")
    _config_args(p, run=False)

    p = sub.add_parser("check-game", help="check that a game meets cmarl's game interface "
                                          "(shapes, determinism, tables, ergodicity, the "
                                          "exact evaluator against simulation, the LP)")
    p.add_argument("name", metavar="NAME", help="the game's name (built in or a plug-in's)")
    p.add_argument("--agents", type=_number_in(1, 1000, int), metavar="N",
                   help="market size to check (default: the game's config default)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a parameter of the game (game.<key>=V) or any config key")
    p.add_argument("--seed", type=_number_in(0, 2**32 - 1, int), default=0, metavar="S")
    p.add_argument("--quick", action="store_true", help="fewer rollouts and steps")

    p = sub.add_parser("plot", help="redraw the figures of a run directory from metrics.csv")
    p.add_argument("dir", metavar="DIR")

    p = sub.add_parser("config", help="print the resolved config as TOML")
    _config_args(p)

    if lab:
        from lab.cli import add_commands

        LAB_COMMANDS.update(add_commands(sub))

    p = sub.add_parser("router", help="a Zenoh router: the rendezvous point of a run")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="tcp endpoint to listen on (default tcp/127.0.0.1:7447; repeatable)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="another router to mesh with (repeatable; it may be down: the router "
                        "keeps trying)")
    p.add_argument("--lease-ms", type=_number_in(100, 600_000, int), default=2000,
                   help="transport lease (ms, 100-600000)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh config file (TLS, ACL, ...)")
    p.add_argument("--run", metavar="RUN_ID", help="the run this router serves (with "
                   "--exit-on-stop)")
    p.add_argument("--exit-on-stop", action="store_true",
                   help="exit once the run's Stop message passes (a compose service ends "
                        "with its run)")

    for name, text in (("env", "the environment server"), ("topology", "the topology service"),
                       ("agent", "one agent"), ("status", "print the state of a running run"),
                       ("recorder", "the recorder: writes the run directory")):
        p = sub.add_parser(name, help=text)
        _zenoh_args(p)
        if name == "recorder":
            p.add_argument("--out", required=True, metavar="DIR", help="run directory to write")
        if name in ("env", "topology", "recorder"):
            p.add_argument("--config", required=True, metavar="FILE",
                           help="the run's resolved config (config.toml of the run directory)")
        if name in ("env", "topology", "recorder"):
            p.add_argument("--checkpoint-dir", metavar="DIR",
                           help=f"save where the {name} stands here as it goes, and resume from "
                                f"it if it is there (a restart)")
        if name == "agent":
            p.add_argument("--config", metavar="FILE",
                           help="the run's config (default: ask the running topology service)")
            p.add_argument("--id", type=_number_in(0, 2**31 - 1, int), metavar="N",
                           help="agent id (default: a free id from the topology service)")
            p.add_argument("--checkpoint-dir", metavar="DIR",
                           help="write checkpoints here and resume from one if it exists")
            p.add_argument("--warm-start", action="store_true",
                           help="resume from a checkpoint of another run or learner config "
                                "(refused otherwise)")
            p.add_argument("--resume-point", type=_number_in(1, 2**31 - 1, int), metavar="R",
                           help="start from the snapshot of resume point R in --checkpoint-dir "
                                "(cmarl run --resume: every role of the run resumes at R)")
            p.add_argument("--detached", action="store_true",
                           help="keep running when the process that started it exits")
            p.add_argument("--id-file", metavar="FILE",
                           help="remember the granted id here; ask for it again on restart")
    return parser


def _zenoh_args(p) -> None:
    p.add_argument("--connect", default=os.environ.get("CMARL_CONNECT", "tcp/127.0.0.1:7447"),
                   type=_endpoints, metavar="ENDPOINT", help="the router's endpoint, or meshed routers' "
                   "endpoints comma-separated (env CMARL_CONNECT)")
    p.add_argument("--run", default=os.environ.get("CMARL_RUN", "default"), metavar="RUN_ID",
                   help="run id: the key prefix cmarl/<run>/ (env CMARL_RUN)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint this process listens on for its peers "
                        "(default tcp/127.0.0.1:0; env CMARL_LISTEN)")
    p.add_argument("--zenoh-config", metavar="FILE", default=os.environ.get("CMARL_ZENOH_CONFIG"),
                   help="Zenoh config file for anything else (TLS, access control, endpoints)")
    p.add_argument("--identity", metavar="DIR", default=os.environ.get("CMARL_IDENTITY"),
                   help="log in to a secure run as this identity (a directory written by "
                        "`cmarl secure init` or `cmarl run --secure`; for an agent, also a "
                        "directory of agent identities to take a free one from; env "
                        "CMARL_IDENTITY)")
    p.add_argument("--connect-timeout", type=_number_in(0, 86_400, low_open=True), default=30.0,
                   metavar="S",
                   help="seconds to keep trying to reach the router and the run")


def main(argv=None) -> int:
    try:
        argv = sys.argv[1:] if argv is None else argv
        args = build_parser(lab=not (argv and argv[0] in ROLES)).parse_args(argv)
    except UsageError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_USAGE
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    try:
        return {**COMMANDS, **LAB_COMMANDS}[args.command](args)
    except (ConfigError, UsageError, StateFileError) as exc:
        print(f"cmarl: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("cmarl: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (TransportError, RuntimeError) as exc:
        print(f"cmarl: {exc}", file=sys.stderr)
        return EXIT_FAIL


# -- commands -------------------------------------------------------------------------------------


def cmd_config(args) -> int:
    sys.stdout.write(_load(args).as_toml())
    return 0


def cmd_bound(args) -> int:
    from environment import game_from_config
    from environment.evaluation import bound_key, lp_bound

    cfg = _load(args)
    bound = lp_bound(game_from_config(cfg), key=bound_key(cfg))
    if bound is None:
        print(f"cmarl bound: game {cfg.game!r} has no tables to solve the LP on; its runs are "
              "judged by Monte Carlo evaluation, with no bound", file=sys.stderr)
        return EXIT_FAIL
    j_star, lam = bound.as_tuple()
    print(f"game              {cfg.game}")
    print(f"agents            {cfg.agents}")
    print(f"J* (LP bound)     {j_star:.10g}")
    print("lambda* (dual)    " + ", ".join(f"{x:.10g}" for x in lam))
    return 0


def cmd_check_game(args) -> int:
    from environment.check import main as check_main

    argv = [args.name, "--seed", str(args.seed)]
    if args.agents is not None:
        argv += ["--agents", str(args.agents)]
    for kv in args.set:
        argv += ["--set", kv]
    return check_main(argv + (["--quick"] if args.quick else []))


def cmd_plot(args) -> int:
    from recorder.plots import draw_figures

    path = os.path.join(args.dir, "metrics.csv")
    if not os.path.exists(path):
        raise UsageError(f"{path} does not exist: DIR must be a run directory")
    try:
        for p in draw_figures(args.dir):
            print(p)
    except (ValueError, KeyError) as exc:
        print(f"cmarl: cannot read {path}: {exc}", file=sys.stderr)
        return EXIT_FAIL
    return 0


def cmd_run(args) -> int:
    from environment import game_from_config
    from environment.evaluation import run_bound, slow_bound
    from recorder.summary import print_summary
    from topology.weights import rho_of_config

    from .progress import Progress

    plan = None
    if args.resume:
        from . import resume

        given = [f"--{k.replace('_', '-')}" for k in ("preset", "config", "agents", "steps", "seed",
                                                       "transport", "eval_every", "out")
                 if getattr(args, k, None) is not None] + (["--secure"] if args.secure else [])
        if given:
            raise UsageError(f"--resume continues DIR with its own config and directory; "
                             f"{', '.join(given)} cannot be given with it")
        plan = resume.plan(args.resume, dict(parse_override(kv) for kv in args.set))
        cfg, args.out = plan.cfg, args.resume
    else:
        cfg = _load(args)
    if args.routers > 1 and (args.secure or cfg.transport != "zenoh"):
        raise UsageError("--routers meshes the routers of an open Zenoh run; a secure run has "
                         "one router (restarted, and the roles reconnect: docs/restarts.md)")
    out = args.out or default_out_dir()
    game = game_from_config(cfg)
    if not args.quiet and slow_bound(cfg, game):
        print(f"cmarl run: solving the LP bound of {cfg.game} over every (state, joint action) "
              "(minutes for the largest; kept in the bound cache for the next run)", flush=True)
    bound = run_bound(cfg, game)  # solved once for the whole run
    try:  # only now: a refused config leaves no empty run directory behind
        os.makedirs(out, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create run directory {out}: {exc.strerror}") from None
    rho = rho_of_config(cfg)
    if not args.quiet:
        features = dict(cfg.game_params).get("features")
        print(f"cmarl run: {cfg.game}, {cfg.agents} agents, {cfg.steps} rounds, seed "
              f"{cfg.seed}, {f'{features} features, ' if features else ''}{cfg.transport} "
              f"transport -> {out}")
        judged = "no LP bound: judged by Monte Carlo evaluation" if bound is None else \
            f"LP bound J* = {bound.j_star:.6g}, lambda* = " + \
            ", ".join(f"{x:.6g}" for x in bound.lambda_star)
        print(f"consensus weights: {cfg.topology}, rho = {rho:.4f} (spectral norm of "
              f"E[Xi^T (I - 11^T/N) Xi]); {judged}")
    if args.secure and cfg.transport != "zenoh":
        raise UsageError("--secure guards the Zenoh transport; the loopback one never leaves "
                         "this process")
    if plan is not None:
        resume.prepare(plan)
        if not args.quiet:
            print(f"cmarl run: resumes run {plan.run_id} at round {plan.point}, agents "
                  f"{', '.join(map(str, plan.market))}")
    bar = Progress(cfg.steps, quiet=args.quiet, initial=0 if plan is None else plan.point)
    try:
        if cfg.transport == "loopback":
            from .loopback_run import run_loopback

            summary = run_loopback(cfg, out, progress=bar, quiet=args.quiet, bound=bound,
                                   figures=not args.no_figures)
        else:
            from .launcher import run_zenoh

            summary = run_zenoh(cfg, out, progress=bar, quiet=args.quiet, bound=bound,
                                secure=args.secure, routers=args.routers,
                                figures=not args.no_figures,
                                ready_line=args.print_ready or not args.quiet, resume=plan)
    finally:
        bar.close()
    summary["rho"] = rho
    if not args.quiet:
        print_summary(summary, out, figures=not args.no_figures)
    return 0 if summary.get("completed", True) else EXIT_FAIL


def cmd_secure(args) -> int:
    from runtime.keys import check_run_id

    from .secure import create

    try:
        check_run_id(args.run)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    listen = args.listen or ["tls/127.0.0.1:7447"]
    bad = [e for e in listen if not e.startswith("tls/")]
    if bad:
        raise UsageError(f"a secure router listens on tls/ endpoints only, got {bad[0]}")
    try:
        path = create(args.dir, args.run, args.max_agents, args.host, listen, args.mounted_at)
    except OSError as exc:
        raise UsageError(f"cannot write {args.dir}: {exc.strerror}") from None
    except ValueError as exc:  # a --host the certificate cannot name
        raise UsageError(f"cmarl secure init: {exc}") from None
    print(f"credentials of run {args.run!r} in {args.dir}: the router's config {path}; "
          f"identities env, topology, recorder, observer, agent-0 .. agent-{args.max_agents - 1}")
    return 0


def default_out_dir() -> str:
    """runs/<timestamp>, made unique: two runs started in the same second get two folders."""
    import datetime  # here: no role process needs it

    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    path, n = os.path.join("runs", stamp), 1
    while os.path.exists(path):
        n += 1
        path = os.path.join("runs", f"{stamp}-{n}")
    return path


MAINS = {"router": "cmarl.router", "env": "environment.main", "topology": "topology.main",
         "agent": "agent.main", "status": "cmarl.status", "recorder": "recorder.main"}


def _role(name):
    def command(args) -> int:
        import importlib

        from runtime.keys import check_run_id

        try:
            if getattr(args, "run", None) is not None:
                check_run_id(args.run)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        if getattr(args, "listen", None) is None and os.environ.get("CMARL_LISTEN"):
            args.listen = [os.environ["CMARL_LISTEN"]]
        return importlib.import_module(MAINS[name]).main(args)

    return command


COMMANDS = {"run": cmd_run, "bound": cmd_bound, "plot": cmd_plot, "config": cmd_config,
            "check-game": cmd_check_game,
            "secure": cmd_secure,
            **{n: _role(n) for n in ROLES}}

if __name__ == "__main__":
    sys.exit(main())
