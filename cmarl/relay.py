"""A TCP relay that adds latency: `python3 -m cmarl.relay --listen H:P --to H:P --delay-ms D`.

Every chunk read on either side is written to the other side D milliseconds later, in order
(a link of one-way delay D; the round trip grows by 2 D). The kernel here has no netem qdisc,
so cmarl's latency faults use this on a client's link to the router (cmarl/netlab.py). It prints
one ready line once it listens, and ends on SIGTERM.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay: float):
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue = asyncio.Queue()

    async def deliver():
        while True:
            due, data = await queue.get()
            if data is None:
                break
            wait = due - loop.time()
            if wait > 0:
                await asyncio.sleep(wait)  # the latency being simulated
            writer.write(data)
            await writer.drain()
        writer.close()

    task = asyncio.create_task(deliver())
    try:
        while True:
            data = await reader.read(65536)
            if not data:
                break
            queue.put_nowait((loop.time() + delay, data))
    except (ConnectionError, OSError):
        pass
    queue.put_nowait((0.0, None))
    try:
        await task
    except (ConnectionError, OSError):
        pass


async def _serve(listen: tuple[str, int], to: tuple[str, int], delay: float) -> None:
    async def on_client(reader, writer):
        try:
            up_reader, up_writer = await asyncio.open_connection(*to)
        except OSError:
            writer.close()
            return
        await asyncio.gather(_pipe(reader, up_writer, delay), _pipe(up_reader, writer, delay))

    server = await asyncio.start_server(on_client, *listen)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    print(f"cmarl relay: ready on {listen[0]}:{listen[1]} -> {to[0]}:{to[1]}, "
          f"{delay * 1e3:g} ms each way", flush=True)
    async with server:
        await stop.wait()


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"must be HOST:PORT, got {text!r}")
    return host, int(port)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m cmarl.relay", description=__doc__)
    p.add_argument("--listen", type=_address, required=True)
    p.add_argument("--to", type=_address, required=True)
    p.add_argument("--delay-ms", type=float, required=True)
    args = p.parse_args(argv)
    if not 0 <= args.delay_ms <= 10_000:
        print("cmarl relay: --delay-ms must lie in [0, 10000]", file=sys.stderr)
        return 2
    try:
        asyncio.run(_serve(args.listen, args.to, args.delay_ms / 1e3))
    except OSError as exc:
        print(f"cmarl relay: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
