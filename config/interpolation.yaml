# interpolation_node parameters (teto_ros); see docs/vfi.md. Load with:
#   ros2 run teto_ros interpolation_node --ros-args --params-file config/interpolation.yaml
# Offline: add  -p bag:=BAG [-p out_bag:=OUT.mcap] [-p video:=OUT.mp4]
interpolation_node:
  ros__parameters:
    bag: ""  # offline mode: the bag to read (empty: live mode)
    out_bag: ""  # offline mode: also write the frames to this bag (.mcap file or directory)
    video: ""  # offline mode: also write the frames as H.264 MP4
    side_by_side: false  # video: the input beside the interpolated frames
    factor: 4  # K: output frames per input frame interval [1 .. 64]
    backend: "splat"  # splat (events, weight-free), blend, frame_flow, nearest, diffusion (needs weights)
    backend_options: "{}"  # JSON object of backend options, e.g. '{"flow_options": {"refine_iters": 1}}'
    image_topic: "/camera/image_raw"  # input images (rgb8, bgr8, mono8)
    event_topic: "/event_camera/events"  # input events
    event_type: "event_camera_msgs/msg/EventPacket"  # live event message type
    frame_id: ""  # empty = the input images' frame_id
    max_pending: 4  # live: images waiting for interpolation before the oldest is dropped
    event_wait_s: 0.2  # live: how long an interval waits after its closing image for the events up to it
    diagnostics_period_s: 1.0  # /diagnostics period
