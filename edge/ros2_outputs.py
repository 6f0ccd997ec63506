"""The daemon's results on ROS 2 topics (``ros2_outputs:`` in daemon.yaml; the ``[ros2]`` extra).

Each output is optional (its topic null: off); all of them share one rclpy context and node, and
one executor thread that runs the diagnostics timer:

* ``markers`` (``visualization_msgs/MarkerArray``): every committed report as a sphere at its
  position in ``frame_id`` (the world frame of the odometry the reports are built in), the size of
  its class's largest extent, in the class's colour (``edge.artifacts``, its first colour), and a
  text above it: class, median confidence, number of observations (``helmet 0.87 n=5``). Markers
  are keyed by object (namespace ``earlap/objects`` and ``earlap/labels``, one id per object), so
  a new version of a report moves its object's marker. A ``DELETEALL`` opens each run.
* ``reports`` (``std_msgs/String``): each committed report's header as JSON (``Report.header()``:
  what the outbox stores, without the JPEG bytes).
* ``diagnostics`` (``diagnostic_msgs/DiagnosticArray``, every ``diagnostics_period_s``): one
  status for the daemon (guarantee, rung and graph in use, detector latency, reports, outbox
  backlog, counted errors) and one per camera (state, live rate, largest gap, inferences,
  misses, frames, bad frames), from the daemon's live snapshot (``edge.runreport.snapshot``).
* ``detections`` (``std_msgs/String``): each inferred frame's detections as JSON (camera, stamp,
  seq, size, and per box class, score, x1 y1 x2 y2 in the frame's pixels). A robot with
  ``vision_msgs`` would publish ``vision_msgs/Detection2DArray`` instead (no wheel of it exists
  for this rclpy build; the JSON has the same fields).

The daemon calls :meth:`Ros2Outputs.reports` after each commit and :meth:`Ros2Outputs.detections`
after each detection batch, both from its pipeline thread; a publish that fails is counted
(``ros2_output_failed``), never raised. ``summary.json`` has ``ros2_outputs``: per output the
messages published and failed (:meth:`Ros2Outputs.summary`; the ``DELETEALL`` that opens a run is
not counted).
"""

from __future__ import annotations

import json
import logging
import math
import threading
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from edge.artifacts import ARTIFACTS

log = logging.getLogger(__name__)

__all__ = ["Ros2Outputs", "Ros2OutputsConfig", "detections_json", "diagnostics_statuses", "report_markers"]


class Ros2OutputsConfig(BaseModel):
    """``ros2_outputs:`` in daemon.yaml."""

    model_config = ConfigDict(extra="forbid")
    enabled: bool = Field(False, description="publish the daemon's results on ROS 2 (needs the [ros2] extra)")
    domain_id: int | None = Field(None, ge=0, le=232, description="ROS domain; null: ROS_DOMAIN_ID (or 0)")
    node_name: str = Field("earlap_edge_outputs", pattern=r"^[A-Za-z][A-Za-z0-9_]*$")
    namespace: str = Field("", description="the node's namespace (relative topics resolve in it)")
    frame_id: str = Field("map", description="frame of the report positions: the world frame of the odometry")
    markers: str | None = Field("/earlap/objects", description="visualization_msgs/MarkerArray topic; null: off")
    reports: str | None = Field("/earlap/reports", description="std_msgs/String (report header JSON) topic; null: off")
    diagnostics: str | None = Field("/diagnostics", description="diagnostic_msgs/DiagnosticArray topic; null: off")
    diagnostics_period_s: float = Field(1.0, gt=0, le=60)
    detections: str | None = Field(None, description="std_msgs/String (each inferred frame's detections as JSON); "
                                                     "null: off")
    qos: Literal["reliable", "sensor_data"] = Field("reliable", description="publisher QoS (reliable reaches both kinds "
                                                                            "of subscriber)")
    depth: int = Field(100, ge=1, le=1000, description="messages kept per topic for slow reliable subscribers "
                                                      "(a commit can carry many reports)")


# ---------------------------------------------------------------------------------------------- messages


def _stamp(msg_stamp, t: float) -> None:
    from edge.sources.ros2msg import stamp_to_msg

    if math.isfinite(t) and t > 0:
        stamp_to_msg(t, msg_stamp)


def report_markers(reports, frame_id: str, ids: dict) -> list:
    """Two ``visualization_msgs/Marker`` per report (sphere + text); ``ids``: object id -> marker id,
    extended here."""
    from visualization_msgs.msg import Marker

    out = []
    for r in reports:
        mid = ids.setdefault(r.object_id, len(ids))
        cls = ARTIFACTS[r.label]
        b, g, rr = cls.colors_bgr[0]
        x, y, z = (float(v) for v in r.position)
        side = max(float(cls.size_m[0]), 0.2)
        for ns, kind in (("earlap/objects", Marker.SPHERE), ("earlap/labels", Marker.TEXT_VIEW_FACING)):
            m = Marker()
            m.header.frame_id = frame_id
            _stamp(m.header.stamp, float(r.last_stamp))
            m.ns, m.id, m.type, m.action = ns, mid, kind, Marker.ADD
            m.pose.orientation.w = 1.0
            m.color.r, m.color.g, m.color.b, m.color.a = rr / 255.0, g / 255.0, b / 255.0, 1.0
            if kind == Marker.SPHERE:
                m.pose.position.x, m.pose.position.y, m.pose.position.z = x, y, z
                m.scale.x = m.scale.y = m.scale.z = side
                m.color.a = 0.8
            else:
                m.pose.position.x, m.pose.position.y, m.pose.position.z = x, y, z + side / 2 + 0.25
                m.scale.z = 0.25  # text height, m
                m.text = f"{cls.name} {r.median_confidence:.2f} n={r.n_obs}"
            out.append(m)
    return out


def detections_json(cam: str, wframe, dets) -> str:
    """One inferred frame's detections as JSON (the fields of a vision_msgs/Detection2DArray)."""
    cf = wframe.image
    f = dets.frame
    return json.dumps({
        "camera": cam, "stamp": float(dets.stamp), "seq": int(cf.seq),
        "width": int(f.width) if f is not None and f.image is not None else None,
        "height": int(f.height) if f is not None and f.image is not None else None,
        "detections": [{"class": lab, "score": round(float(s), 4), "box": [round(float(v), 2) for v in b]}
                       for lab, s, b in zip(dets.labels, dets.scores, dets.boxes)],
    }, separators=(",", ":"))


def _kv(key, value):
    from diagnostic_msgs.msg import KeyValue

    kv = KeyValue()
    kv.key = str(key)
    kv.value = "" if value is None else (f"{value:.3f}" if isinstance(value, float) else str(value))
    return kv


def diagnostics_statuses(snap: dict, ladder: dict | None, robot_id: str) -> list:
    """``diagnostic_msgs/DiagnosticStatus`` for the daemon and each camera from a live snapshot."""
    from diagnostic_msgs.msg import DiagnosticStatus as D

    level = {"ok": D.OK, "degraded": D.WARN, "failed": D.ERROR}
    st = D()
    st.name, st.hardware_id = "earlap: daemon", robot_id
    st.level = level.get(snap.get("status"), D.STALE)
    errors = snap.get("errors") or {}
    st.message = f"{snap.get('status')}; guarantee {snap.get('guarantee')}; {sum(errors.values())} counted errors"
    vals = [("uptime_s", snap.get("uptime_s")), ("guarantee", snap.get("guarantee")),
            ("rung", (ladder or {}).get("chosen")), ("graph", (ladder or {}).get("graph")),
            ("detector_latency_ms", (snap.get("detector") or {}).get("latency_ms")),
            ("reports", snap.get("reports")), ("outbox_backlog", snap.get("outbox_pending")),
            ("forwarder_link_up", (snap.get("forwarder") or {}).get("link_up"))]
    vals += [(f"stage_{k}", v) for k, v in (snap.get("stages") or {}).items()]
    vals += [(f"error:{k}", v) for k, v in sorted(errors.items())]
    st.values = [_kv(k, v) for k, v in vals]
    out = [st]
    for cam, m in (snap.get("cameras") or {}).items():
        c = D()
        c.name, c.hardware_id = f"earlap: camera {cam}", robot_id
        c.level = D.OK if m["state"] == "active" else (D.WARN if m["state"] == "waiting" else D.ERROR)
        if m["state"] == "active" and m.get("misses"):
            c.level = D.WARN
        c.message = m["state"]
        c.values = [_kv(k, m.get(k)) for k in ("rate_hz", "max_gap_ms", "inferences", "misses", "frames", "bad_frames")]
        out.append(c)
    return out


# ---------------------------------------------------------------------------------------------- the node


class Ros2Outputs:
    """The publishers (module doc). ``daemon``: what it reads (``snapshot()``, ``ladder``,
    ``count(kind, n, detail)``, ``cfg.filters.comms.robot_id``)."""

    def __init__(self, cfg: Ros2OutputsConfig, daemon, where: str = "ros2_outputs"):
        from edge.sources.ros2msg import RosNode, import_rclpy, qos_profile

        import_rclpy(where)
        from std_msgs.msg import String

        self.cfg = cfg
        self.daemon = daemon
        self.ids: dict = {}
        #: per output: messages published (a MarkerArray, a report header, a DiagnosticArray, a
        #: frame's detections) and publishes that failed; ``summary()`` puts them in summary.json
        self.stats = {"published": {}, "failed": {}}
        self.acked_at_close: dict[str, bool] | None = None
        self._lock = threading.Lock()
        self._timer = None
        self.ros = RosNode(cfg.node_name, cfg.namespace, cfg.domain_id, where)
        node = self.ros.node
        self.node_fqn, self.domain_id = node.get_fully_qualified_name(), self.ros.context.get_domain_id()
        qos = qos_profile(cfg.qos, cfg.depth)
        # the map (markers, report headers) latched: RViz started after the daemon, or a subscriber
        # whose discovery completes after the first commit, still gets the last `depth` of them
        latched = qos_profile(cfg.qos, cfg.depth, latched=True)
        self._pub = {}
        try:
            if cfg.markers:
                from visualization_msgs.msg import MarkerArray

                self._pub["markers"] = node.create_publisher(MarkerArray, cfg.markers, latched)
            if cfg.reports:
                self._pub["reports"] = node.create_publisher(String, cfg.reports, latched)
            if cfg.diagnostics:
                from diagnostic_msgs.msg import DiagnosticArray

                self._pub["diagnostics"] = node.create_publisher(DiagnosticArray, cfg.diagnostics, qos)
            if cfg.detections:
                self._pub["detections"] = node.create_publisher(String, cfg.detections, qos)
        except Exception as exc:  # an invalid topic name
            self.ros.close()
            from earlap.errors import UserError
            from edge.sources.ros2msg import error_line

            raise UserError(f"{where}: cannot create a publisher: {error_line(exc)}; fix the topic names") from None
        self.stats = {"published": {k: 0 for k in self._pub}, "failed": {k: 0 for k in self._pub}}

    def _failed(self, what: str, exc: Exception) -> None:
        f = self.stats["failed"]
        f[what] = f.get(what, 0) + 1
        self.daemon.count("ros2_output_failed", detail=f"publishing {what}: {type(exc).__name__}: {exc}")

    def start(self) -> None:
        """The run starts: markers of an earlier run are cleared, diagnostics begin."""
        if "markers" in self._pub:
            from visualization_msgs.msg import Marker, MarkerArray

            m = Marker()
            m.header.frame_id = self.cfg.frame_id
            m.action = Marker.DELETEALL
            arr = MarkerArray()
            arr.markers = [m]
            self._publish("markers", arr, count=False)
        if "diagnostics" in self._pub and self._timer is None:
            self._timer = self.ros.node.create_timer(self.cfg.diagnostics_period_s, self.publish_diagnostics)

    def _publish(self, key: str, msg, count: bool = True) -> None:
        try:
            self._pub[key].publish(msg)
            if count:
                self.stats["published"][key] += 1
        except Exception as exc:  # a context shut down under us, a serialization bug
            self._failed(key, exc)

    def reports(self, reports) -> None:
        """Committed reports: markers and headers."""
        if not reports:
            return
        try:
            if "markers" in self._pub:
                from visualization_msgs.msg import MarkerArray

                arr = MarkerArray()
                arr.markers = report_markers(reports, self.cfg.frame_id, self.ids)
                self._publish("markers", arr)
            if "reports" in self._pub:
                from std_msgs.msg import String

                for r in reports:
                    s = String()
                    s.data = r.header_json().decode()
                    self._publish("reports", s)
        except Exception as exc:
            self._failed("reports", exc)

    def detections(self, cam: str, wframe, dets) -> None:
        if dets is None or "detections" not in self._pub:
            return
        try:
            from std_msgs.msg import String

            s = String()
            s.data = detections_json(cam, wframe, dets)
            self._publish("detections", s)
        except Exception as exc:
            self._failed("detections", exc)

    def publish_diagnostics(self) -> None:
        try:
            from diagnostic_msgs.msg import DiagnosticArray

            d = self.daemon
            arr = DiagnosticArray()
            arr.header.stamp = self.ros.node.get_clock().now().to_msg()
            arr.status = diagnostics_statuses(d.snapshot(), d.ladder, d.cfg.filters.comms.robot_id)
            self._publish("diagnostics", arr)
        except Exception as exc:
            self._failed("diagnostics", exc)

    def close(self, linger_s: float = 1.0) -> None:
        """Stop the timer; give reliable subscribers up to ``linger_s`` to acknowledge what was
        published last (the final commit's reports), then release the node."""
        if self._timer is not None:
            try:
                self._timer.cancel()
            except Exception:
                pass
        if linger_s > 0 and not self.ros.closed:
            from rclpy.duration import Duration

            self.acked_at_close = {}
            for key, pub in self._pub.items():
                try:
                    self.acked_at_close[key] = bool(pub.wait_for_all_acked(Duration(seconds=linger_s)))
                except Exception:
                    self.acked_at_close[key] = False
        self.ros.close()

    def summary(self) -> dict:
        """summary.json's ``ros2_outputs``: per output its topic, the messages published and the
        publishes that failed, and (after :meth:`close`) whether every subscriber acknowledged
        everything within the linger (reliable QoS; None: not closed yet)."""
        topics = {k: getattr(self.cfg, k) for k in self._pub}
        return {"node": self.node_fqn, "domain_id": self.domain_id, "qos": self.cfg.qos, "topics": topics,
                "published": dict(self.stats["published"]), "failed": dict(self.stats["failed"]),
                "failed_total": sum(self.stats["failed"].values()), "acked_at_close": self.acked_at_close}
