"""The `cmarl` command.

Exit codes: 0 success, 1 a run that failed, 2 bad usage or bad configuration (with a one-line
reason on stderr), 130 interrupted.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from .config import ConfigError, load_config, parse_override
from .transport import TransportError

EXIT_FAIL, EXIT_USAGE, EXIT_INTERRUPTED = 1, 2, 130
EXTRA_COMMANDS: dict = {}  # filled by cmarl.research.add_commands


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


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line and exit 2, like every other usage error here
        raise UsageError(f"{self.prog}: {message}")


def _config_args(p: argparse.ArgumentParser, run: bool = True) -> None:
    p.add_argument("--preset", default="paper", help="paper (the seed's settings) or tuned")
    p.add_argument("--config", metavar="FILE", help="TOML file of config keys (flat)")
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
    if overrides.get("eval_every") is not None and "log_every" not in overrides:
        # a user who asks for evaluations every E rounds should not have to align log_every
        import math

        from .config import PRESETS, Config

        log_every = PRESETS.get(args.preset, {}).get("log_every", Config.log_every)
        overrides["log_every"] = math.gcd(log_every, overrides["eval_every"])
    return load_config(args.preset, args.config, overrides)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="cmarl", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("run", help="run the experiment and write a run directory")
    _config_args(p)
    p.add_argument("--out", metavar="DIR", help="run directory (default runs/<timestamp>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no role logs")

    p = sub.add_parser("bound", help="print the LP bound J* and the optimal multiplier")
    _config_args(p, run=False)

    p = sub.add_parser("plot", help="redraw the figures of a run directory from metrics.csv")
    p.add_argument("dir", metavar="DIR")

    p = sub.add_parser("config", help="print the resolved config as TOML")
    _config_args(p)

    from .research import add_commands

    EXTRA_COMMANDS.update(add_commands(sub))

    p = sub.add_parser("router", help="a Zenoh router: the rendezvous point of a run")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="tcp endpoint to listen on (default tcp/127.0.0.1:7447; repeatable)")
    p.add_argument("--lease-ms", type=_number_in(100, 600_000, int), default=2000,
                   help="transport lease (ms, 100-600000)")
    p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh config file (TLS, ACL, ...)")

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
        if name == "agent":
            p.add_argument("--config", metavar="FILE",
                           help="the run's config (default: ask the running topology service)")
            p.add_argument("--id", type=_number_in(0, 2**31 - 1, int), metavar="N",
                           help="agent id (default: a free id from the topology service)")
            p.add_argument("--checkpoint-dir", metavar="DIR",
                           help="write checkpoints here and resume from one if it exists")
            p.add_argument("--detached", action="store_true",
                           help="keep running when the process that started it exits")
            p.add_argument("--id-file", metavar="FILE",
                           help="remember the granted id here; ask for it again on restart")
    return parser


def _zenoh_args(p) -> None:
    p.add_argument("--connect", default=os.environ.get("CMARL_CONNECT", "tcp/127.0.0.1:7447"),
                   metavar="ENDPOINT", help="the router's endpoint (env CMARL_CONNECT)")
    p.add_argument("--run", default=os.environ.get("CMARL_RUN", "default"), metavar="RUN_ID",
                   help="run id: the key prefix cmarl/<run>/ (env CMARL_RUN)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint this process listens on for its peers "
                        "(default tcp/127.0.0.1:0; env CMARL_LISTEN)")
    p.add_argument("--zenoh-config", metavar="FILE", default=os.environ.get("CMARL_ZENOH_CONFIG"),
                   help="Zenoh config file for anything else (TLS, access control, endpoints)")
    p.add_argument("--connect-timeout", type=_number_in(0, 86_400, low_open=True), default=30.0,
                   metavar="S",
                   help="seconds to keep trying to reach the router and the run")


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except UsageError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_USAGE
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    try:
        return {**COMMANDS, **EXTRA_COMMANDS}[args.command](args)
    except (ConfigError, UsageError) as exc:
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


def _lp_bound(cfg, game):
    """The LP bound, or a config error that says what to change."""
    from .runner import lp_bound

    try:
        return lp_bound(cfg, game)
    except RuntimeError as exc:
        raise ConfigError(f"this game has no LP bound: {exc}") from None


def cmd_bound(args) -> int:
    from .runner import build_game

    cfg = _load(args)
    game = build_game(cfg)
    j_star, lam = _lp_bound(cfg, game)
    print(f"agents            {cfg.agents}")
    print(f"J* (LP bound)     {j_star:.10g}")
    print("lambda* (dual)    " + ", ".join(f"{x:.10g}" for x in lam))
    return 0


def cmd_plot(args) -> int:
    from .plots import draw_figures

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
    from . import runner

    cfg = _load(args)
    out = args.out or runner.default_out_dir()
    game = runner.build_game(cfg)
    j_star, lam_star = _lp_bound(cfg, game)
    from .config import check_lambda_max

    check_lambda_max(cfg, lam_star)
    try:  # only now: a refused config leaves no empty run directory behind
        os.makedirs(out, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"cannot create run directory {out}: {exc.strerror}") from None
    rho = runner.rho_estimate(cfg)
    if not args.quiet:
        print(f"cmarl run: {cfg.agents} agents, {cfg.steps} rounds, seed {cfg.seed}, "
              f"{cfg.features} features, {cfg.transport} transport -> {out}")
        print(f"consensus weights: {cfg.topology}, rho = {rho:.4f} (spectral norm of "
              f"E[Xi^T (I - 11^T/N) Xi]); LP bound J* = {j_star:.6g}, lambda* = "
              + ", ".join(f"{x:.6g}" for x in lam_star))
    bar = None if args.quiet else Progress(cfg.steps)
    if cfg.transport == "loopback":
        summary = runner.run_loopback(cfg, out, progress=bar, quiet=args.quiet)
    else:
        from .launcher import run_zenoh

        summary = run_zenoh(cfg, out, progress=bar, quiet=args.quiet)
    if bar is not None:
        bar.close()
    summary["rho"] = rho
    if not args.quiet:
        print_summary(summary, out)
    return 0 if summary.get("completed", True) else EXIT_FAIL


def print_summary(s: dict, out: str) -> None:
    def f(x, spec=".6g"):
        return "-" if x is None else format(x, spec)

    g = s["G"][0] if s.get("G") else None
    gb = s["G_minus_b"][0] if s.get("G_minus_b") else None
    rows = [
        ("rounds", f(s["steps"], "d")),
        ("agents live at the end", ", ".join(map(str, s["live_agents"]))),
        ("exact J (final joint policy)", f(s["J"])),
        ("LP bound J*", f(s["lp_bound"]["J_star"])),
        ("J / J*", f(s.get("J_over_J_star"), ".4f")),
        ("exact G", f(g)),
        ("G - b", f(gb, "+.5f")),
        ("mean multiplier", ", ".join(f(x) for x in s["lambda_mean"])),
        ("LP multiplier lambda*", ", ".join(f(x) for x in s["lp_bound"]["lambda_star"])),
        ("multiplier spread", f(s["lambda_spread"], ".3e")),
        ("rounds per second", f(s["steps_per_s"], ".1f")),
        ("wall time (s)", f(s["wall_s"], ".2f")),
        ("join/leave events", str(len(s.get("events", [])))),
        ("messages dropped", str(s.get("dropped_messages", 0))),
    ]
    width = max(len(k) for k, _ in rows)
    print()
    print("-" * (width + 24))
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    print("-" * (width + 24))
    print(f"wrote {out}/: config.toml metrics.csv summary.json policy.npy "
          f"multipliers.png objective.png")


class Progress:
    """A one-line progress bar on stderr (redrawn at most ten times a second)."""

    def __init__(self, total: int, stream=sys.stderr):
        self.total, self.stream = total, stream
        self.start = time.perf_counter()
        self.last = 0.0
        self.tty = stream.isatty()

    def __call__(self, done: int) -> None:
        now = time.perf_counter()
        if now - self.last < (0.1 if self.tty else 5.0) and done < self.total:
            return
        self.last = now
        frac = done / self.total if self.total else 1.0
        rate = done / (now - self.start) if now > self.start else 0.0
        bar = "#" * int(30 * frac)
        line = f"[{bar:<30}] {done}/{self.total} rounds {rate:,.0f}/s"
        self.stream.write(("\r" + line) if self.tty else (line + "\n"))
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _role(name):
    def command(args) -> int:
        from . import processes

        from .keys import check_run_id

        try:
            if hasattr(args, "run"):
                check_run_id(args.run)
        except ValueError as exc:
            raise UsageError(str(exc)) from None
        if getattr(args, "listen", None) is None and os.environ.get("CMARL_LISTEN"):
            args.listen = [os.environ["CMARL_LISTEN"]]
        return getattr(processes, f"{name}_main")(args)

    return command


COMMANDS = {"run": cmd_run, "bound": cmd_bound, "plot": cmd_plot, "config": cmd_config,
            **{n: _role(n) for n in ("router", "env", "topology", "agent", "status", "recorder")}}

if __name__ == "__main__":
    sys.exit(main())
