"""What each role process spends importing, before it does any work:

    python3 -m lab.import_bench [--repeats 10] [--bytecode] [--tree DIR ...]

One short `cmarl run --transport zenoh` with PYTHONPROFILEIMPORTTIME=1 lists, from each role's
log, the modules that role imported in a real run (lazy imports included, in their order).
Each list is then imported again in a quiet process of its own, under `-X importtime`, and the
time of everything after `site` is added up: the sandbox or a distribution's own `.pth` hooks
are not the role's. Several ``--tree`` checkouts are measured interleaved (A B A B ...), so a
drift of the machine's speed falls on each alike; with no ``--tree``, the checkout this script
belongs to.

``--bytecode`` measures with .pyc files, as a wheel install or the Docker image has them: a
warm-up pass writes them under a prefix in a temporary folder. Without it, as the environment
is: where it sets PYTHONDONTWRITEBYTECODE and a checkout holds no __pycache__ (the test
session writes them), each import compiles the checkout's sources again.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile

ROLES = ("router", "env", "topology", "agent-0")  # the processes a `cmarl run` starts
HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def after_site(lines) -> tuple[list[str], float]:
    """The top-level modules imported after ``site`` and their cumulative milliseconds, from
    `-X importtime` output."""
    names, total, seen = [], 0, False
    for line in lines:
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        fields = line[len("import time:"):].split("|")
        if len(fields) != 3 or fields[2].startswith("  "):
            continue
        name = fields[2].strip()
        if name == "site":
            seen = True
        elif seen:
            names.append(name)
            total += int(fields[1])
    return names, total / 1000


def environ(tree: str, cache: str | None) -> dict:
    env = dict(os.environ, PYTHONPATH=tree)
    env.pop("PYTHONPROFILEIMPORTTIME", None)
    if cache is not None:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = cache
    return env


def role_imports(tree: str, scratch: str) -> dict[str, list[str]]:
    """Each role's top-level imports in a 30-round Zenoh run of ``tree``."""
    out = os.path.join(scratch, "run")
    shutil.rmtree(out, ignore_errors=True)
    env = dict(environ(tree, None), PYTHONPROFILEIMPORTTIME="1")
    p = subprocess.run([sys.executable, "-m", "cmarl.cli", "run", "--transport", "zenoh",
                        "--steps", "30", "--out", out], cwd=scratch, env=env,
                       capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"lab.import_bench: the run of {tree} failed:\n{p.stderr[-2000:]}")
    found = {}
    for role in ROLES:
        log = os.path.join(out, "logs", f"{role}.log")
        if os.path.exists(log):
            with open(log, errors="replace") as fh:
                found[role] = [n for n in after_site(fh)[0] if n != "__main__"]
    return found


def sample(tree: str, names: list[str], cache: str | None) -> float:
    code = "\n".join(f"import {n}" for n in names)
    p = subprocess.run([sys.executable, "-X", "importtime", "-c", code], cwd=tree,
                       env=environ(tree, cache), capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"lab.import_bench: importing the modules of {tree} failed:\n"
                         f"{p.stderr[-2000:]}")
    return after_site(p.stderr.splitlines())[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m lab.import_bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=10, help="samples of each role (default 10)")
    p.add_argument("--bytecode", action="store_true", help="with .pyc files (see above)")
    p.add_argument("--tree", action="append", metavar="DIR",
                   help="a checkout to measure (repeatable; default: this one)")
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error("--repeats must be at least 1")
    trees = [os.path.abspath(t) for t in (args.tree or [HERE])]
    for t in trees:
        if not os.path.isfile(os.path.join(t, "cmarl", "cli.py")):
            p.error(f"--tree {t} is not a cmarl checkout")
    with tempfile.TemporaryDirectory(prefix="import-bench-") as scratch:
        caches = {t: os.path.join(scratch, f"pyc-{i}") if args.bytecode else None
                  for i, t in enumerate(trees)}
        lists = {t: role_imports(t, scratch) for t in trees}
        for t in trees:  # warm-up: the .pyc files, and the file cache
            for names in lists[t].values():
                sample(t, names, caches[t])
        times = {t: {r: [] for r in lists[t]} for t in trees}
        for i in range(args.repeats):
            for t in trees if i % 2 == 0 else trees[::-1]:
                for role, names in lists[t].items():
                    times[t][role].append(sample(t, names, caches[t]))
    kind = "with bytecode" if args.bytecode else "bytecode as the environment has it"
    print(f"imports after site, ms ({kind}; {args.repeats} samples each): min / median")
    print(f"{'checkout':40s}" + "".join(f"{r:>16s}" for r in ROLES))
    for t in trees:
        cells = "".join(f"{min(v):8.0f} / {statistics.median(v):<5.0f}" if (v := times[t].get(r))
                        else f"{'-':>16s}" for r in ROLES)
        print(f"{t[-40:]:40s}{cells}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
