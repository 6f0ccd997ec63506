import os
import subprocess
import sys

# Keep the suite predictable on a shared 2-core machine.
os.environ.setdefault("OMP_NUM_THREADS", "2")
os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".venv", "numba-cache"))

# On a fresh checkout numba compiles every kernel on its first call, all of it inside the first test
# that runs the daemon (116.6 s cold against 68.7 s with this warm-up on an idle Zen 5:
# bench/results/amd-epyc-2c-24g-03f5c8/suite_warmup.json), while the second core idles (the suite is
# one process). `edge warmup` compiles them into the same cache in the background meanwhile; a test
# that needs a kernel before it is ready compiles it itself, as it would without the warm-up (numba
# writes its cache files atomically). EARLAP_TEST_WARMUP=0 turns it off.
_warmup = None


def pytest_sessionstart(session):
    global _warmup
    if os.environ.get("EARLAP_TEST_WARMUP", "1") == "0" or _warmup is not None:
        return
    # The first daemon test renders the synthetic rig (the simulator's kernels) first, then warms up
    # the hot path: so the background takes the hot path first and the simulator last
    groups = [a for g in ("lidar", "sharpness", "detector", "sim") for a in ("--group", g)]
    cache = os.environ["NUMBA_CACHE_DIR"]
    os.makedirs(cache, exist_ok=True)
    log = open(os.path.join(cache, "warmup.log"), "w")
    edge = "import sys; from edge.cli import main; raise SystemExit(main(sys.argv[1:]))"
    _warmup = subprocess.Popen([sys.executable, "-c", edge, "warmup", "--jobs", "1", *groups], stdout=log,
                               stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=os.environ.copy())
    log.close()


def pytest_sessionfinish(session, exitstatus):
    if _warmup is not None and _warmup.poll() is None:
        _warmup.terminate()
        try:
            _warmup.wait(timeout=10)
        except subprocess.TimeoutExpired:
            _warmup.kill()
            _warmup.wait()
