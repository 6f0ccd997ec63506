"""Health and Prometheus metrics over HTTP, and CPU time by component.

:class:`MetricsServer` serves ``/metrics`` (Prometheus text format, from its own
``CollectorRegistry``: no global state) and ``/health`` (JSON: ``ok`` / ``degraded`` /
``failed``, per-camera state, rate and largest gap, the forwarder) on a small threading HTTP
server, bound to 127.0.0.1 by default. Values are pulled from a callback when scraped, so the
hot loop never touches the HTTP side.

:class:`CpuMeter` measures where the CPU goes, from the kernel's per-thread accounting
(``/proc/self/task/<tid>/stat``: user + system time of every thread, onnxruntime's own pool
threads included), grouped by the component each thread was registered for; threads that were
not registered (onnxruntime's intra-op pool, OpenCV's workers) are "native". Inside a thread,
:meth:`CpuMeter.span` attributes ``time.thread_time`` deltas to sub-components (e.g. the
inference thread's pre-processing vs the ONNX run). ``os.times()`` gives the process total.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Callable

log = logging.getLogger(__name__)

__all__ = ["CpuMeter", "MetricsServer", "process_cpu_s", "rss_bytes"]

_TICK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def process_cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def rss_bytes() -> dict[str, int]:
    """Resident memory (VmRSS, RssAnon, RssFile) from /proc/self/status, bytes (empty if unavailable)."""
    out = {}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                k, _, v = line.partition(":")
                if k in ("VmRSS", "RssAnon", "RssFile", "VmHWM"):
                    out[k] = int(v.split()[0]) * 1024
    except OSError:
        pass
    return out


def _thread_cpu_table() -> dict[int, float]:
    """tid -> CPU seconds (user + system) of every thread of this process."""
    out = {}
    base = "/proc/self/task"
    try:
        tids = os.listdir(base)
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"{base}/{tid}/stat") as f:
                stat = f.read()
        except OSError:
            continue
        rest = stat[stat.rfind(")") + 2 :].split()
        # fields after the command: state(3) ... utime(14) stime(15) -> indices 11, 12 here
        try:
            out[int(tid)] = (int(rest[11]) + int(rest[12])) / _TICK
        except (IndexError, ValueError):
            continue
    return out


class CpuMeter:
    """CPU seconds per component (see the module doc)."""

    def __init__(self):
        self._lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        """Start the accounting again, now (a run starts: what opening and planning cost is not in it)."""
        with self._lock:
            self._threads: dict[int, str] = {}  # native tid -> component
            self._finished: dict[str, float] = {}  # CPU of threads that ended
            self._gone: set[int] = set()  # tids of finished threads (the OS thread may linger after join)
            self._spans: dict[str, float] = {}
            self._t0_wall = time.monotonic()
            self._t0_proc = process_cpu_s()
            self._t0_threads = _thread_cpu_table()

    def register(self, component: str) -> None:
        """Attribute the calling thread's CPU to ``component``."""
        tid = threading.get_native_id()
        with self._lock:
            self._threads[tid] = component
            self._gone.discard(tid)

    def finish(self) -> None:
        """Call at the end of a registered thread: keeps its CPU after the thread is gone."""
        tid = threading.get_native_id()
        cpu = time.thread_time()
        with self._lock:
            comp = self._threads.pop(tid, None)
            if comp is not None:
                self._gone.add(tid)
                self._finished[comp] = self._finished.get(comp, 0.0) + cpu - self._t0_threads.get(tid, 0.0)

    def add(self, component: str, seconds: float) -> None:
        with self._lock:
            self._spans[component] = self._spans.get(component, 0.0) + seconds

    @contextmanager
    def span(self, component: str):
        """Attribute this thread's CPU inside the block to ``component`` (a sub-component)."""
        t0 = time.thread_time()
        try:
            yield
        finally:
            self.add(component, time.thread_time() - t0)

    def snapshot(self) -> dict:
        """CPU seconds by thread component, by span, the process total and the wall time."""
        table = _thread_cpu_table()
        with self._lock:
            threads = dict(self._threads)
            by = dict(self._finished)
            spans = dict(self._spans)
            gone = set(self._gone)
        native = 0.0
        for tid, cpu in table.items():
            if tid in gone:
                continue  # already counted when it finished
            d = cpu - self._t0_threads.get(tid, 0.0)
            comp = threads.get(tid)
            if comp is None:
                native += d
            else:
                by[comp] = by.get(comp, 0.0) + d
        by["native"] = native  # unregistered threads: onnxruntime's pool, the main thread, ...
        wall = time.monotonic() - self._t0_wall
        return {"wall_s": wall, "process_s": process_cpu_s() - self._t0_proc, "threads": by, "spans": spans,
                "per_thread_available": bool(table)}


class _NoCpu:
    """A CPU meter that measures nothing (:class:`CpuMeter`'s three methods), for parts run without one."""

    def register(self, component: str) -> None:
        pass

    def finish(self) -> None:
        pass

    def add(self, component: str, seconds: float) -> None:
        pass


NO_CPU = _NoCpu()


class _Handler(BaseHTTPRequestHandler):
    server_version = "earlap-edge"

    def do_GET(self):  # noqa: N802 (http.server's name)
        srv: MetricsServer = self.server.owner  # type: ignore[attr-defined]
        try:
            if self.path.startswith("/metrics"):
                body, ctype, code = srv.render_metrics(), "text/plain; version=0.0.4; charset=utf-8", 200
            elif self.path.startswith("/health"):
                h = srv.health()
                body = (json.dumps(h, default=_json_default) + "\n").encode()
                ctype, code = "application/json", 200 if h.get("status") != "failed" else 503
            else:
                body, ctype, code = b"not found: try /metrics or /health\n", "text/plain", 404
        except Exception as exc:  # a broken collector must not kill the server
            log.exception("metrics: request failed")
            body, ctype, code = f"error: {exc}\n".encode(), "text/plain", 500
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, fmt, *args):  # quiet: scrapes every few seconds would flood the log
        log.debug("metrics: " + fmt, *args)


def _json_default(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return str(v)


class MetricsServer:
    """``/metrics`` and ``/health`` over HTTP; ``snapshot()`` returns the daemon's live state.

    ``snapshot`` returns a dict with ``cameras`` (name -> {state, rate_hz, max_gap_ms,
    inferences, misses, frames, bad_frames}), ``detector`` ({latency_ms}), ``stages`` (counts),
    ``reports``, ``outbox_pending``, ``forwarder`` ({alive, link_up}) and ``status``.
    """

    def __init__(self, snapshot: Callable[[], dict], host: str = "127.0.0.1", port: int = 9108):
        from prometheus_client import CollectorRegistry

        self.snapshot = snapshot
        self.registry = CollectorRegistry(auto_describe=True)
        self.registry.register(_Collector(self))
        try:
            self.httpd = ThreadingHTTPServer((host, port), _Handler)
        except OSError as exc:
            from earlap.errors import UserError

            raise UserError(f"metrics: cannot listen on {host}:{port} ({exc.strerror}); set metrics.port "
                            "(0 = any free port) or metrics.enabled: false") from None
        self.httpd.daemon_threads = True
        self.httpd.owner = self  # type: ignore[attr-defined]
        self.host, self.port = self.httpd.server_address[:2]
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self, cpu: CpuMeter | None = None) -> "MetricsServer":
        def serve():
            if cpu is not None:
                cpu.register("metrics")
            try:
                self.httpd.serve_forever(poll_interval=0.5)
            finally:
                if cpu is not None:
                    cpu.finish()

        self._thread = threading.Thread(target=serve, name="metrics", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and release the socket (idempotent; also for a server never started)."""
        if self._thread is not None:
            self.httpd.shutdown()
            self._thread.join(timeout=5)
            self._thread = None
        self.httpd.server_close()

    close = stop

    def render_metrics(self) -> bytes:
        from prometheus_client import generate_latest

        return generate_latest(self.registry)

    def health(self) -> dict:
        s = self.snapshot()
        return {
            "status": s.get("status", "ok"),
            "uptime_s": s.get("uptime_s"),
            "guarantee": s.get("guarantee"),
            "cameras": s.get("cameras", {}),
            "forwarder": s.get("forwarder", {}),
            "outbox_pending": s.get("outbox_pending"),
            "reports": s.get("reports"),
        }


class _Collector:
    def __init__(self, server: MetricsServer):
        self.server = server

    def describe(self):
        return []

    def collect(self):
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

        s = self.server.snapshot()
        cams = s.get("cameras", {})

        def gauge(name, doc, key, scale=1.0):
            g = GaugeMetricFamily(name, doc, labels=["camera"])
            for c, m in cams.items():
                v = m.get(key)
                if v is not None and not (isinstance(v, float) and math.isnan(v)):
                    g.add_metric([c], float(v) * scale)
            return g

        def counter(name, doc, key):
            g = CounterMetricFamily(name, doc, labels=["camera"])
            for c, m in cams.items():
                g.add_metric([c], float(m.get(key) or 0))
            return g

        yield gauge("earlap_camera_rate_hz", "detections per second, last 5 s", "rate_hz")
        yield gauge("earlap_camera_max_gap_seconds", "largest gap between detections since start", "max_gap_ms", 1e-3)
        yield gauge("earlap_camera_active", "1 when the camera delivers frames", "active")
        yield counter("earlap_camera_inferences", "detector runs per camera", "inferences")
        yield counter("earlap_camera_deadline_misses", "gaps above 1/rate + tolerance", "misses")
        yield counter("earlap_camera_frames", "frames received", "frames")
        yield counter("earlap_camera_bad_frames", "frames rejected (corrupt, wrong shape, ...)", "bad_frames")
        st = CounterMetricFamily("earlap_stage_detections", "detections passing each stage", labels=["stage"])
        for k, v in (s.get("stages") or {}).items():
            st.add_metric([k], float(v))
        yield st
        lat = s.get("detector", {}).get("latency_ms")
        if lat is not None:
            g = GaugeMetricFamily("earlap_detector_latency_seconds", "last detector run, wall time")
            g.add_metric([], float(lat) / 1e3)
            yield g
        g = GaugeMetricFamily("earlap_outbox_pending", "reports not yet acknowledged by the base")
        g.add_metric([], float(s.get("outbox_pending") or 0))
        yield g
        g = CounterMetricFamily("earlap_reports", "reports committed to the outbox")
        g.add_metric([], float(s.get("reports") or 0))
        yield g
        fw = s.get("forwarder") or {}
        g = GaugeMetricFamily("earlap_link_up", "1 when the base acknowledged recently")
        g.add_metric([], 1.0 if fw.get("link_up") else 0.0)
        yield g
        g = CounterMetricFamily("earlap_errors", "counted errors by kind", labels=["kind"])
        for k, v in (s.get("errors") or {}).items():
            g.add_metric([k], float(v))
        yield g
