"""The bus's own floor: ping-pong round trip of a 40-byte message between two Python
processes over the same kind of Zenoh connection the emulation uses (clients of a Python
router on loopback, FIFO subscribers). One round trip = two hops = a lockstep round's floor.

    python bench/floor.py [--count K]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from qnash.bus import open_session  # noqa: E402
from qnash.up import free_port  # noqa: E402


def pong(endpoint: str) -> None:
    with open_session(connect=[endpoint]) as s:
        pub = s.declare_publisher("floor/pong")
        sub = s.declare_subscriber("floor/ping", zenoh.handlers.FifoChannel(256))
        while (m := sub.recv().payload.to_bytes()) != b"stop":
            pub.put(m)


def measure(count: int = 3000) -> dict:
    """Median, p99 round trip (us) and CPU of the ping side per round trip (us)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    q = [sys.executable, "-m", "qnash"]
    router = subprocess.Popen(q + ["router", "--listen", ep], cwd=ROOT, stderr=subprocess.DEVNULL)
    other = subprocess.Popen([sys.executable, __file__, "--pong", ep], cwd=ROOT)
    try:
        with open_session(connect=[ep]) as s:
            pub = s.declare_publisher("floor/ping")
            sub = s.declare_subscriber("floor/pong", zenoh.handlers.FifoChannel(256))
            while True:  # until the other side answers
                pub.put(b"x" * 40)
                time.sleep(0.05)
                if sub.try_recv() is not None:
                    break
            time.sleep(0.2)
            while sub.try_recv() is not None:
                pass
            rtt = np.empty(count)
            c0 = time.process_time()
            for j in range(count):
                t = time.perf_counter()
                pub.put(b"x" * 40)
                sub.recv()
                rtt[j] = time.perf_counter() - t
            cpu = (time.process_time() - c0) / count
            pub.put(b"stop")
    finally:
        other.wait(10)
        router.terminate()
        router.wait(10)
    return {"rtt_p50_us": float(np.median(rtt) * 1e6), "rtt_p99_us": float(np.percentile(rtt, 99) * 1e6),
            "cpu_us": cpu * 1e6}


def main() -> None:
    if len(sys.argv) == 3 and sys.argv[1] == "--pong":
        return pong(sys.argv[2])
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=3000)
    r = measure(ap.parse_args().count)
    print(f"round trip p50 {r['rtt_p50_us']:.0f} us, p99 {r['rtt_p99_us']:.0f} us "
          f"(ceiling {1e6 / r['rtt_p50_us']:.0f} rounds/s); ping CPU {r['cpu_us']:.0f} us per round trip")


if __name__ == "__main__":
    main()
