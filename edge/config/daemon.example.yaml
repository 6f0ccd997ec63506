# daemon.yaml for `edge run --config daemon.yaml`: every key with its default and meaning.
# Paths are relative to this file's folder; "pkg:calib/rigs/d455x5.yaml" is a file inside the
# installed packages. Unknown keys are errors. docs/daemon.md explains each section.
version: 1                      # schema version of this file
robot_id: husky1                # id in every report (overrides filters.comms.robot_id)
rig: pkg:calib/rigs/d455x5.yaml # cameras, LiDAR, extrinsics (edge-calib check RIG)
bundle: /opt/earlap/bundles/demo  # the detector bundle edge-export build wrote
mode: strict                    # strict: refuse an infeasible rate plan; best-effort: equal shares
cameras: null                   # rig cameras to run; null: every camera a source provides

detector:
  target: cpu                   # cpu (INT8 for onnxruntime) | reference (fp32) | tensorrt | cuda
  backend: ort                  # ort (onnxruntime) | tensorrt (a native engine from the bundle)
  threads: null                 # onnxruntime intra-op threads; null: all cores (spinning is always off)
  providers: null               # override the execution providers, e.g. [tensorrt, cuda]
  allow_fallback: false         # accept CPU when the requested provider is missing
  iou: null                     # NMS IoU; null: the bundle's
  max_det: null                 # detections per frame; null: the bundle's
  graph: null                   # pin one graph by its bundle key (e.g. cpu_u8s8_rr_640x384); null: the most
                                # accurate rung whose rate plan holds, its fastest graph right for this CPU

rate:
  hz: 5.0                       # guaranteed inferences per second per camera
  margin: 0.1                   # fraction of each period kept free for latency variation
  headroom: 0.06                # schedule 6 % faster than hz: rate >= hz, and room for latency variation in the gap bar
  jitter_tolerance_ms: null     # allowed excess of a gap over 1/hz; null: 10 % of the period (20 ms)
  plan: auto                    # auto (round robin when it fits, else batch) | round_robin (batch 1 in turn) | batch (one batch of N)
  overhead_ms: 1.0              # per inference beyond the measured latency (hand-off)
  warmup_runs: 2                # detector runs discarded before measuring
  measure_runs: 30              # detector runs measured per plan; feasibility uses their 95th percentile
  intake_load: true             # measure while the intake's own work (every camera's sharpness at its rate) runs beside
  intake_load_hz: 25.0          # the intake load's frame rate for a camera whose stream states none
  step_down: true               # while running, step to a lower rung when the detector's runs no longer fit the plan
  step_down_window: 25          # runs per block judged by their 95th percentile
  step_down_strikes: 2          # blocks in a row over the allowed run time before a step down
  step_down_probation: 4        # a rung's first blocks: one block over the allowed time steps down
  stall_after_s: 0.3            # a camera with no frame for this long leaves the cycle
  extra:
    enabled: true               # spare capacity to cameras that see something
    hold_s: 1.0                 # a camera stays interesting this long after a detection
    min_interval_s: 0.0         # no extra inference sooner than this after the camera's last

threads:
  intake_nice: 10               # camera/LiDAR/odometry threads yield the cores to inference (Linux nice, per thread)
  pipeline_nice: 5              # the pipeline thread (f2..f4) likewise

window:
  capacity: 8                   # frames kept per camera between two inferences
  max_age_s: 0.5                # older frames are dropped
  sharpness: fast               # full | fast (edge.sharpness; fast ranks like full, costs half)

sources:                        # at least one; each camera from exactly one source
  - kind: synthetic             # the simulated rig (see docs/daemon.md for every key)
    seed: 0
    world: {kind: tunnel, length_m: null, n_artifacts: 7, n_distractors: 6, clutter: 1.0}
    route: {length_m: 30.0, duration_s: 60.0, start_m: 2.0, turn_deg_s: 60.0, out_and_back: true, loop: true}
    camera_hz: 25.0
    lidar_hz: 10.0
    odometry_hz: 50.0
    key_every: 7                # frames per rendered keyframe (the others are its blurred twin)
    format: nv12                # nv12 | bgr: what the simulated cameras deliver
    cameras: null               # null: every rig camera
    lidar: true
    odometry_noise: {sigma_xy_per_m: 0.0, sigma_yaw_per_m: 0.0}
    blur: {exposure_s: 0.016, sway_px: 7.0, min_px: 3.0}
    cache_dir: null             # null: $EARLAP_CACHE/synthetic or ~/.cache/earlap/synthetic
    workers: null               # render processes; null: all cores
    speed: 1.0                  # replay speed
    faults: []                  # e.g. [{target: rear_left, kind: stall, start_s: 20, end_s: 40}]
  # - kind: opencv              # a V4L2 device, a video file or an RTSP/HTTP stream
  #   camera: front
  #   uri: /dev/video0          # or 0, or video.mp4, or rtsp://192.168.1.10/stream
  #   api: any                  # any | v4l2 | ffmpeg | gstreamer
  #   width: 1280
  #   height: 800
  #   fps: 30
  #   fourcc: YUYV
  #   realtime: true            # files: replay at the file's rate
  #   loop: false               # files: start over at the end
  #   reopen_after_s: 1.0       # live: reopen after this long without a frame
  #   check_size: true          # refuse frames whose size differs from the rig camera's
  # - kind: folder              # images + timestamps
  #   camera: front_left
  #   path: images/front_left
  #   pattern: "*.png"
  #   timestamps: images/front_left.txt   # "NAME STAMP" or "STAMP" lines
  #   stamp_from: auto          # auto | file | name | rate
  #   rate_hz: 25.0
  #   realtime: true
  #   speed: 1.0
  #   loop: false
  #   check_size: true
  # - kind: bag                 # ROS1 .bag or ROS2 bag directory
  #   path: run.bag
  #   cameras: {front: /front/color/image_raw}   # null: the rig's topics
  #   lidar: auto               # PointCloud2 topic; auto: the rig LiDAR's topic
  #   odometry: auto            # Odometry topic; auto: the only one
  #   speed: 1.0                # 0: as fast as read
  #   stamps: header            # header | bag
  #   typestore: auto           # for bags without message definitions
  # - kind: ros2                # live ROS 2 topics (needs the [ros2] extra; docs/sources.md)
  #   cameras: {front: /front/color/image_raw}   # null: the rig's topics; or {front: {topic: T, type: auto, camera_info: auto}}
  #                             #   type: auto | image | compressed; camera_info: auto (beside the image topic) | TOPIC | null
  #   lidar: auto               # PointCloud2 topic; auto: the rig LiDAR's topic; null: none
  #   lidar_frame: auto         # header.frame_id clouds must have; auto: the rig LiDAR's name; null: any (another refuses at start, is counted after)
  #   odometry: auto            # Odometry topic; auto: the only one published at start; null: none
  #   odom_frame: odom          # header.frame_id odometry must have (null: any): another refuses at start, is counted after
  #   base_frame: base_link     # child_frame_id odometry must have (null: any)
  #   camera_info: check        # check (refuse a mismatch with the rig) | warn | ignore
  #   info_tol_px: 1.0          # fx, fy, cx, cy may differ by this many pixels
  #   info_tol_dist: 0.001      # a distortion coefficient may differ by this much
  #   check_size: true          # frames of another size than the rig camera's are counted bad
  #   qos: sensor_data          # sensor_data (best effort) | reliable
  #   depth: 5                  # messages kept per topic
  #   domain_id: null           # null: ROS_DOMAIN_ID (or 0)
  #   node_name: earlap_edge
  #   namespace: ""
  #   start_timeout_s: 5.0      # wait this long at start for publishers, CameraInfo, first odometry / cloud

thresholds: {}                  # f1 per-class t_l overrides of the bundle's, e.g. {rope: 0.3}

filters:
  color:                        # f2 (docs/pipeline.md)
    enabled: true
    shrink: 0.1
    max_pixels: 65536
    classes: {}                 # per class: {hsv_ranges: [[[h, s, v], [h, s, v]], ...], beta: 4.0}
  range:                        # LiDAR range of each box (edge.lidar)
    enabled: true
    estimator: cluster          # mean (the paper) | median | percentile | mode | cluster
    max_scan_age_s: 0.15        # the scan nearest the frame's stamp, if within this (motion-compensated)
    scan_wait_s: 2.0            # the longest a detection waits for a scan still to come (a sweep is published after it ends)
    lidar_stall_s: 1.0          # a LiDAR silent this long is a dropout: detections stop waiting for its scans
    min_points: 3               # fewer in-box points used: no range (bearing only)
    percentile: 20.0
    bin_m: 0.2
    window_bins: 3
    cluster_frac: 0.25
    cluster_min: 3
    scans_kept: 20              # recent scans kept (the pipeline may lag the cameras)
  size:                         # g_size (edge.size)
    enabled: true
    tol: 0.22314                # log(1.25): 25 % beyond the class's extents costs nothing
    sigma: 0.3
    no_range: 1.0               # g_size without a LiDAR range (neutral)
  reconciler:                   # f3 (docs/pipeline.md)
    d_min_m: 0.5
    alpha_min_deg: 10.0
    gate_scope: label
    d_max_m: 25.0
    bearing_tol_deg: 8.0
    bearing_sigma_widen: 3.0
    bearing_max_deg: 30.0
    range_gate_m: 3.0
    w_bearing: 1.0
    max_graph_obs: 24
    max_objects: 10000
    pose_sigma_rot_rad: 0.01
    pose_sigma_trans_m: 0.05
    bearing_sigma_rad: 0.015
    range_sigma_m: 0.15
    range_sigma_frac: 0.02
    robust: huber
    huber_k: 1.345
    point_prior_sigma_m: 10.0
    default_range_m: 5.0
    max_lm_iterations: 30
    id_prefix: null
  reconciler_solver: process    # f3's factor graphs in a worker process (gtsam holds the GIL while it optimizes) | inline
  comms:                        # f4 (docs/pipeline.md)
    robot_id: robot             # overridden by the top-level robot_id when that is set
    min_observations: 2
    min_median_confidence: 0.0
    median_ref: 0.5
    alpha: {kind: saturating, k: 2.0, n_full: 10}
    max_images: 4
    image_mode: crop
    crop_context: 0.5
    crop_min_side: 96
    image_max_side: 384
    jpeg_quality: 80
    min_interval_s: 1.0

poses:                          # odometry history (edge.poses)
  capacity: 4096
  max_gap_s: 0.5
  max_extrapolation_s: 0.1
  wait_s: 0.5                   # the longest a detection waits for the odometry of its time (the odometry thread fell behind)
  stall_s: 1.0                  # odometry silent this long is a dropout: detections stop waiting for its poses

outbox:
  path: outbox.db               # relative to --out
  jsonl: true                   # outbox.db.jsonl: one report header per line

transport:                      # the forwarder to the base station (edge receive)
  enabled: false
  endpoint: tcp://127.0.0.1:5599
  window: 4
  ack_timeout_s: 5.0
  poll_interval_s: 0.2
  reconnect_ivl_s: 0.2
  reconnect_ivl_max_s: 5.0
  heartbeat_ivl_s: 1.0
  heartbeat_timeout_s: 4.0
  flush_timeout_s: 5.0          # at shutdown, keep delivering up to this long
  budget_bytes_per_s: null      # the link budget S_b in bytes/s (null: none), e.g. 2000
  budget_window_s: 60.0         # no window this long carries more than budget x window bytes
  curve: null                   # only known robots (edge keys; null: plain text, warned at start):
                                #   {secret_key: keys/ROBOT.key_secret, server_key: keys/base.key}

metrics:                        # /metrics (Prometheus) and /health (JSON)
  enabled: true
  host: 127.0.0.1               # 0.0.0.0 exposes it on every interface
  port: 9108                    # 0: any free port

logging:
  format: text                  # text | json (one object per line)
  level: info                   # debug | info | warning | error
  file: null                    # also log to this file (relative to --out)

status:
  enabled: null                 # live status line; null: when stderr is a terminal
  interval_s: 1.0

split:                          # the robot on two computers: edge run --role detector | mapper (docs/pipeline.md)
  transport: zmq                # zmq | ros2 (a topic; needs the [ros2] extra)
  endpoint: tcp://127.0.0.1:5600  # zmq: the mapper binds it, the detector connects (tcp://MAPPER_HOST:5600)
  hwm: 10000                    # zmq: observations queued on the detector while the mapper is away
  topic: /earlap/observations   # ros2: sensor_msgs/CompressedImage, header JSON in format, the crop in data
  depth: 1000                   # ros2: QoS keep-last depth (reliable, transient local): kept for a late or slow mapper
  domain_id: null               # ros2: null: ROS_DOMAIN_ID (or 0)
  namespace: ""                 # ros2: the nodes' namespace
  end_timeout_s: 10.0           # the detector's stop waits this long for the mapper to take the rest and the end message
  commit_interval_s: 0.5        # the mapper commits f4's reports this often

ros2_outputs:                   # results on ROS 2 topics (needs the [ros2] extra; docs/sources.md); topic null: off
  enabled: false
  domain_id: null               # null: ROS_DOMAIN_ID (or 0)
  node_name: earlap_edge_outputs
  namespace: ""
  frame_id: map                 # frame of the report positions (the odometry's world frame, e.g. odom)
  markers: /earlap/objects      # visualization_msgs/MarkerArray: a sphere + label per reported object
  reports: /earlap/reports      # std_msgs/String: each committed report's header as JSON
  diagnostics: /diagnostics     # diagnostic_msgs/DiagnosticArray: daemon + per camera
  diagnostics_period_s: 1.0
  detections: null              # std_msgs/String: each inferred frame's detections as JSON (e.g. /earlap/detections)
  qos: reliable                 # reliable | sensor_data
  depth: 100                    # messages kept per topic for slow reliable subscribers
