"""The Zenoh transport's own contract: no thread is inside zenoh once the bus is closed.

A player's coordinator watch calls bus.linked() every 0.2 s on its own thread; if it is
inside zenoh while the process exits, the runtime's teardown kills the process (SIGSEGV or
SIGABRT: a CI run lost a finished `qnash up` to player5's -11). Without the bus's lock this
script dies in almost every run (58 of 60 measured)."""
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent("""
    import threading, time
    from qnash.bus import ZenohBus, open_session
    from qnash.transport import BusError
    bus = ZenohBus(open_session(listen=["tcp/127.0.0.1:0"]))
    def spin():  # the watch, without its sleep: always inside zenoh
        while True:
            try:
                bus.linked()
            except BusError:
                return
    threading.Thread(target=spin, daemon=True).start()
    time.sleep(0.05)
    bus.close()
    try:
        bus.put("qnash/test", b"")
    except BusError:
        print("closed")
""")


def test_a_thread_inside_zenoh_at_close_does_not_crash_the_exit():
    for _ in range(8):
        p = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                           timeout=60)
        assert (p.returncode, p.stdout.strip()) == (0, "closed"), p.stderr[-2000:]


ROLE = textwrap.dedent("""
    import atexit, sys
    atexit.register(lambda: print("teardown"))
    sys.argv = ["qnash", *sys.argv[1:]]
    from qnash.cli import main
    main()
""")


def test_a_role_process_ends_without_interpreter_teardown():
    """player, jammer, coordinator and router leave by os._exit once their command is done
    (zenoh's threads outlive the session: one entering Python during teardown aborted a
    finished player, -6): no atexit handler runs, the exit code and the one line stay."""
    p = subprocess.run([sys.executable, "-c", ROLE, "player", "--id", "1", "--connect",
                        "tcp/127.0.0.1:9", "--wait", "0.5"], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 1, (p.returncode, p.stderr)  # no router: BusError's code
    assert "cannot open a Zenoh session" in p.stderr
    assert "teardown" not in p.stdout and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1, p.stderr
    # any other command tears down as usual
    p = subprocess.run([sys.executable, "-c", ROLE, "schedule", "--help"], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 0 and "teardown" in p.stdout


def test_up_and_the_bus_name_one_default_port():
    from qnash.bus import DEFAULT_ENDPOINT
    from qnash.up import DEFAULT_PORT

    assert DEFAULT_ENDPOINT == f"tcp/127.0.0.1:{DEFAULT_PORT}"
