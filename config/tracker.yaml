# tracker_node parameters (teto_ros). Ranges are enforced by the node (ParameterDescriptor
# ranges + a parameter callback); see docs/nodes.md. Load with:
#   ros2 run teto_ros tracker_node --ros-args --params-file \
#     $(ros2 pkg prefix teto_ros)/share/teto_ros/config/tracker.yaml   (installed copy)
tracker_node:
  ros__parameters:
    event_topic: "/event_camera/events"  # event topic (event_camera_msgs/EventPacket by default)
    event_type: "event_camera_msgs/msg/EventPacket"  # or event_array_msgs/msg/EventArray, dvs_msgs/msg/EventArray, prophesee_event_msgs/msg/EventArray
    image_topic: ""  # optional sensor_msgs/Image for overlays; empty = none
    event_qos_depth: 1000  # BEST_EFFORT KEEP_LAST depth of the event subscription
    frame_id: ""  # empty = the event messages' frame_id
    marker_scale: 0.001  # metres per pixel in ~/tracks_markers
    image_downsample: 1  # image topics at 1/f of the sensor size (~/flow in its pixels) {1, 2, 4}
    diagnostics_period_s: 1.0  # /diagnostics period
    output_qos_depth: 5  # RELIABLE KEEP_LAST depth of the outputs
    drain_max: 500  # queued event messages taken per callback without the executor (0 = off; ~8x the message rate)
    intake_hold_ms: 50.0  # the event callback keeps polling for messages this long before returning to the executor
    estimator_process: true  # the estimator runs in its own process (false = a thread of this one)
    intake_poll_ms: 2.0  # poll interval of the empty queue while holding (ms)
    raw_intake: true  # EventPacket as CDR bytes parsed without a message object (false = typed rclpy messages)
    gil_switch_interval_ms: 0.0  # sys.setswitchinterval in ms; 0 = Python's default (5 ms)
    cv_threads: -1  # cv2.setNumThreads of the node and the estimator process; -1 = OpenCV's default
    keep_freed_memory: true  # glibc malloc keeps freed memory for reuse (no page faults on the per-output buffers)
    executor_threads: 1  # 1 = SingleThreadedExecutor (estimation runs in its own worker thread), >1 = MultiThreadedExecutor
    backend: "classical"  # motion backend: 'classical' (weight-free) or 'teto' (needs a checkpoint) {classical, teto}
    backend_options: "{}"  # JSON object of backend options; '{"preset": "accurate"}' = classical's more accurate, slower setting (offline)
    checkpoint: ""  # path of the TETO checkpoint (backend 'teto'); empty = none
    device: "auto"  # torch device for learned backends: auto, cpu, cuda, cuda:N
    n_events: 300000  # N: number of most recent events per stack (paper: 300000) [1000 .. 1e+07]
    bins: 10  # B: temporal bins with exponentially growing event counts (paper: 10) [1 .. 16]
    stack_mode: "sum"  # per-bin accumulation: 'sum' of polarities or 'latest' polarity {sum, latest}
    rate_hz: 30.0  # output rate in event time (Hz) [0.5 .. 1000]
    buffer_events: 0  # rolling buffer capacity in events; 0 = automatic (2 N) [0 .. 1e+08]
    max_tracks: 256  # maximum number of tracked query points [0 .. 20000]
    seeding: "grid"  # automatic query seeding: grid, corners or none {grid, corners, none}
    grid_spacing: 0.0  # seed spacing / minimum distance between tracks in px; 0 = from max_tracks [0 .. 1000]
    reseed_every: 1  # re-seed dead tracks every this many outputs [1 .. 10000]
    min_confidence: 0.3  # a seeded track whose confidence stays below this dies [0 .. 1]
    mask_enabled: true  # compute the event motion mask
    mask_n_wide: 10000  # motion mask wide window (events; paper: 10000) [10 .. 1e+07]
    mask_n_narrow: 1000  # motion mask narrow window (events; paper: 1000) [1 .. 1e+07]
    render_events: 30000  # events shown in ~/event_frame (most recent) [100 .. 1e+07]
    history_length: 10  # outputs kept per track for trails in overlays/markers [0 .. 1000]
    max_gap_s: 1.0  # event-time gap after which the output clock re-synchronises (s) [0.01 .. 3600]
    backward_reset_ms: 10.0  # sensor time going back more than this restarts the stream (ms) [0 .. 1e+06]
    max_width: 4096  # messages claiming a wider sensor are refused (fault geometry_too_large) [1 .. 65535]
    max_height: 4096  # messages claiming a taller sensor are refused (fault geometry_too_large) [1 .. 65535]
