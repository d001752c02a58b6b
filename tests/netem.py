"""Network emulation for the separate-hosts tests, for a kernel without the `netem` qdisc.

Delay: a small TCP proxy (`python -m tests.netem proxy LISTEN TARGET --delay S`) that
forwards bytes both ways and holds every chunk it reads for a fixed time before writing it
on (chunks keep their order; the pipe is not throttled: a chunk's delay does not add to the
next one's). Loss: iptables' `statistic` match (random drop), see the tests.

Watching a run: `python -m tests.netem rounds --connect EP` prints the highest round the
medium has closed (from `qnash/RUN/coordinator/round`), one line whenever it grows.

Both are meant to run inside a network namespace (`ip netns exec NS python -m tests.netem
...`) and both stop by themselves after --max-time seconds.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import socket
import sys
import threading
import time

# --- the delaying proxy ---------------------------------------------------------------

async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay: float,
                stats: dict, direction: str) -> None:
    """Read chunks, and write each one `delay` s after it was read, in order."""
    loop = asyncio.get_running_loop()
    queue: asyncio.Queue = asyncio.Queue()

    async def read():
        try:
            while True:
                data = await reader.read(65536)
                queue.put_nowait((loop.time() + delay, data))
                if not data:
                    return
        except (ConnectionError, OSError):
            queue.put_nowait((loop.time(), b""))

    async def write():
        try:
            while True:
                due, data = await queue.get()
                wait = due - loop.time()
                if wait > 0:
                    await asyncio.sleep(wait)
                if not data:
                    return
                writer.write(data)
                stats[direction] += len(data)
                await writer.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            writer.close()

    await asyncio.gather(read(), write())


def _nodelay(writer: asyncio.StreamWriter) -> None:
    sock = writer.get_extra_info("socket")
    if sock is not None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


async def proxy(listen: tuple[str, int], target: tuple[str, int], delay: float,
                max_time: float) -> dict:
    stats = {"connections": 0, "up": 0, "down": 0}
    tasks: set[asyncio.Task] = set()

    async def serve(r_in, w_in):
        stats["connections"] += 1
        _nodelay(w_in)
        try:
            r_out, w_out = await asyncio.open_connection(*target)
        except OSError as e:
            print(f"netem proxy: cannot reach {target}: {e}", file=sys.stderr, flush=True)
            w_in.close()
            return
        _nodelay(w_out)
        task = asyncio.gather(_pump(r_in, w_out, delay, stats, "up"),
                              _pump(r_out, w_in, delay, stats, "down"))
        tasks.add(task)
        try:
            await task
        finally:
            tasks.discard(task)

    server = await asyncio.start_server(serve, *listen, reuse_address=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGTERM, stop.set)
    print(f"ready {listen[0]}:{listen[1]} -> {target[0]}:{target[1]} delay {delay}",
          flush=True)
    deadline = loop.time() + max_time
    try:
        while not stop.is_set() and loop.time() < deadline:
            try:
                await asyncio.wait_for(stop.wait(), min(5.0, deadline - loop.time()))
            except asyncio.TimeoutError:
                pass
            print(f"netem proxy: {stats}", file=sys.stderr, flush=True)
    finally:
        server.close()
        for t in list(tasks):
            t.cancel()
    return stats


# --- the round watcher ----------------------------------------------------------------

def rounds(connect: str, run: str, max_time: float) -> None:
    from qnash import wire
    from qnash.bus import open_session

    session = open_session(connect=[connect])  # sys.stdout stays ours (see bus.py)
    best = [-1]
    changed = threading.Event()

    def on_round(s):
        try:
            k = wire.decode_round(s.payload.to_bytes())[0]
        except Exception:
            return
        if k > best[0]:
            best[0] = k
            changed.set()

    sub = session.declare_subscriber(wire.round_key(run), on_round)
    print("ready", flush=True)
    deadline = time.monotonic() + max_time
    try:
        while time.monotonic() < deadline:
            if changed.wait(0.5):
                changed.clear()
                print(best[0], flush=True)
                time.sleep(0.02)  # at most ~50 lines/s
    finally:
        sub.undeclare()
        session.close()


def _hostport(s: str) -> tuple[str, int]:
    host, port = s.rsplit(":", 1)
    return host, int(port)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m tests.netem")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("proxy", help="a TCP proxy adding a fixed delay per chunk, both ways")
    p.add_argument("listen", type=_hostport)
    p.add_argument("target", type=_hostport)
    p.add_argument("--delay", type=float, required=True, help="seconds, each way")
    p.add_argument("--max-time", type=float, default=600.0)
    w = sub.add_parser("rounds", help="print the highest closed round as it grows")
    w.add_argument("--connect", required=True)
    w.add_argument("--run", default="default")
    w.add_argument("--max-time", type=float, default=600.0)
    a = ap.parse_args(argv)
    if a.cmd == "proxy":
        stats = asyncio.run(proxy(a.listen, a.target, a.delay, a.max_time))
        print(f"netem proxy: done {stats}", file=sys.stderr, flush=True)
    else:
        rounds(a.connect, a.run, a.max_time)


if __name__ == "__main__":
    main()
