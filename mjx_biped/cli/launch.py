"""Starts N local processes of one run on JAX's distributed runtime (``engine.distributed``).

    python -m mjx_biped.launch -n 2 -- anneal --chains 64 --run-dir runs/a
    python -m mjx_biped.launch -n 2 -- online --motion frontal --chains 4 --run-dir runs/o
    python -m mjx_biped.launch -n 2 -- sweep sweeps/schedules.toml

Each process runs ``python -m mjx_biped.<command> ...`` with ``--coordinator
127.0.0.1:<a free port> --num-processes N --process-id I``, pinned to its share
of this machine's cores (so ``devices.use_cpu_cores`` gives it one
single-threaded device per core of its share).  Process 0's output is
streamed; another's error line is shown with its process id.  If a process
fails, the others are stopped; the exit code is the failed process's (0 if
all finish).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time

from mjx_biped.cli.args import Parser

PROG = "python -m mjx_biped.launch"
COMMANDS = ("anneal", "online", "sweep")
OWN_FLAGS = ("--coordinator", "--num-processes", "--process-id")
STOP_GRACE_S = 5.0  # how long a stopped process may take to exit before it is killed


def parser() -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description="Run one anneal, online or sweep command as N local processes that form "
                                      "one JAX cluster (gloo on CPU): chains (robots) are sharded over every "
                                      "process's devices, process 0 writes the run directory.",
               epilog="Example: python -m mjx_biped.launch -n 2 -- anneal --chains 64. Bad input prints one line "
                      "and exits with code 2.")
    p.add_argument("-n", "--processes", type=int, default=2, help="processes to start (default 2)")
    p.add_argument("--port", type=int, default=None, help="the coordinator's port (default: a free one)")
    p.add_argument("--no-pin", action="store_true", help="do not pin each process to its share of the cores")
    p.add_argument("command", choices=COMMANDS, help="what every process runs")
    p.add_argument("args", nargs=argparse.REMAINDER, help="the command's own flags")
    return p


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def core_shares(n: int) -> list[set[int]] | None:
    """Process i's cores: the usable cores split into ``n`` equal shares (None if there are fewer than ``n``)."""
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    per = len(cores) // n
    return [set(cores[i * per:(i + 1) * per]) for i in range(n)] if per else None


def commands(command: str, args: list[str], n: int, port: int) -> list[list[str]]:
    """The command line of each of the ``n`` processes."""
    own = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(n)]
    return [[sys.executable, "-m", f"mjx_biped.{command}", *args, *own, "--process-id", str(i)] for i in range(n)]


def _relay_errors(proc: subprocess.Popen, i: int) -> threading.Thread:
    """Shows the error lines of process ``i`` (> 0) with its id; the rest of its output is dropped."""
    def relay() -> None:
        for line in proc.stderr:
            if ": error:" in line or "Traceback" in line:
                print(f"[process {i}] {line}", end="", file=sys.stderr, flush=True)
    thread = threading.Thread(target=relay, daemon=True)
    thread.start()
    return thread


def start(argv: list[list[str]], shares: list[set[int]] | None) -> list[subprocess.Popen]:
    """Starts the processes: process 0 on this terminal, the others with their stdout dropped."""
    procs = []
    for i, cmd in enumerate(argv):
        pin = (lambda cores=shares[i]: os.sched_setaffinity(0, cores)) if shares else None
        quiet = dict(stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) if i else {}
        procs.append(subprocess.Popen(cmd, preexec_fn=pin, **quiet))
        if i:
            _relay_errors(procs[-1], i)
    return procs


def wait(procs: list[subprocess.Popen]) -> int:
    """Waits for every process; the first to fail stops the others.  The exit code of the failed one, or 0."""
    while True:
        codes = [p.poll() for p in procs]
        failed = [c for c in codes if c not in (None, 0)]
        if failed:
            stop(procs)
            return failed[0] if failed[0] > 0 else 128 - failed[0]
        if all(c == 0 for c in codes):
            return 0
        time.sleep(0.2)


def stop(procs: list[subprocess.Popen]) -> None:
    """Terminates the processes still running, and kills those that outlive ``STOP_GRACE_S``."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    deadline = time.monotonic() + STOP_GRACE_S
    for p in procs:
        try:
            p.wait(max(deadline - time.monotonic(), 0.0))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def main(argv: list[str] | None = None) -> int:
    p = parser()
    ns = p.parse_args(argv)
    args = ns.args[1:] if ns.args[:1] == ["--"] else ns.args
    if ns.processes < 1:
        p.error(f"-n must be at least 1, got {ns.processes}")
    clash = [a for a in args if a.split("=")[0] in OWN_FLAGS]
    if clash:
        p.error(f"{clash[0].split('=')[0]} is the launcher's to set")
    shares = None if ns.no_pin else core_shares(ns.processes)
    procs = start(commands(ns.command, args, ns.processes, ns.port or free_port()), shares)
    signal.signal(signal.SIGTERM, lambda *_: (stop(procs), sys.exit(143)))
    try:
        return wait(procs)
    except KeyboardInterrupt:
        stop(procs)
        return 130


if __name__ == "__main__":
    sys.exit(main())
