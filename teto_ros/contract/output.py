"""One pipeline output -> the node's output messages, for the live node and for bags alike.

:func:`encode_output` is the only place that decides which message each output topic
carries, its stamp and its frame: ``tracker_node`` calls it with a sink that publishes
(images as CDR bytes, :func:`teto_ros.contract.cdr.image_cdr`), ``teto track`` with one that
writes a bag (message objects). Both give the same messages (tested byte for byte).

A sink is an :class:`OutputSink`: a message factory, the frame id and marker scale to use,
whether images are built as CDR bytes, the image resolution factor (``image_downsample``,
:mod:`teto_ros.contract.downsample`), ``wants(topic)`` (the node: is anyone subscribed)
and ``put(topic, t_ns, msg)``.
"""

from __future__ import annotations

from typing import Any

from teto_ros.contract.cdr import image_cdr
from teto_ros.contract.downsample import downsample_flow, downsample_mask, downsample_rgb
from teto_ros.contract.messages import (
    flow_fields,
    image_fields,
    make_image,
    make_track_cloud,
    mask_fields,
    track_markers_builder,
)

# the overlay images of a PipelineOutput, in the order they are sent
RGB_OUTPUTS = ("flow_viz", "event_frame", "tracks_viz")


class OutputSink:
    """Where :func:`encode_output` sends the messages of one output.

    Subclasses implement :meth:`put` and may override :meth:`wants` and :meth:`flow_sent`;
    ``frame_id``, ``marker_scale`` and ``downsample`` are plain attributes (the node sets
    them from its parameters before each output).

    Args:
        factory: a message factory (:class:`teto_ros.nodes.rclpy_factory.RclpyFactory` or
            :class:`teto_ros.contract.messages.RosbagsFactory`); builds the PointCloud2 and,
            where the CDR builder does not match its types, the MarkerArray.
        frame_id: ``header.frame_id`` of every output message.
        marker_scale: metres per pixel in ``tracks_markers``.
        images_as_cdr: build the images as serialised CDR bytes instead of message objects.
        downsample: publish every image topic at 1/downsample of the sensor resolution
            (``image_downsample``: 1, 2 or 4; flow vectors scaled to match).
    """

    def __init__(self, factory: Any, frame_id: str = "", marker_scale: float = 0.001,
                 images_as_cdr: bool = False, downsample: int = 1) -> None:
        self.factory = factory
        self.downsample = int(downsample)
        self.frame_id = str(frame_id)
        self.marker_scale = float(marker_scale)
        self.images_as_cdr = bool(images_as_cdr)
        # ~/tracks_markers as CDR bytes where the builder matches the factory's Marker type
        self.build_markers, self.markers_as_cdr = track_markers_builder(factory)

    def wants(self, name: str) -> bool:
        """Whether an output topic is to be built at all (default: every one).

        Args:
            name: the topic, relative (e.g. ``"flow"``).

        Returns:
            True to build and send it.
        """
        return True

    def put(self, name: str, t_ns: int, msg: Any) -> None:
        """Send one message on an output topic.

        Args:
            name: the topic, relative (e.g. ``"flow"``).
            t_ns: the output time in ns (the log time of a bag).
            msg: a message object or CDR bytes.
        """
        raise NotImplementedError

    def flow_sent(self, output: Any) -> None:
        """Called right after the flow step (the node records its end-to-end latency here).

        Args:
            output: the pipeline output being encoded.
        """

    def image(self, fields: Any, t_ns: int) -> Any:
        """A sensor_msgs/Image stamped ``t_ns`` in this sink's frame.

        Args:
            fields: :func:`~teto_ros.contract.messages.image_fields`-style fields.
            t_ns: the stamp in ns.

        Returns:
            CDR bytes (``images_as_cdr``) or a message object of the factory.
        """
        if self.images_as_cdr:
            return image_cdr(fields, t_ns, self.frame_id)
        return make_image(self.factory, fields, t_ns, self.frame_id)


def encode_output(output: Any, sink: OutputSink) -> None:
    """Build and send the messages of one pipeline output.

    Topics in order: ``flow`` (32FC2), ``tracks`` (PointCloud2), ``tracks_markers``, the
    rgb8 overlays that were rendered (``flow_viz``, ``event_frame``, ``tracks_viz``) and
    ``motion_mask`` (mono8, stamped with the time the causal mask describes). Every message
    is stamped with ``output.t_ros_ns`` unless noted; a topic the sink does not want is not
    built. The images are at 1/``sink.downsample`` of the sensor resolution (the flow in
    pixels of that image); tracks and markers stay in sensor pixels.

    Args:
        output: a :class:`teto_ros.motion.pipeline.PipelineOutput` (or anything with its
            fields ``t_ros_ns``, ``flow``, ``tracks``, ``history``, ``mask``,
            ``mask_t_ros_ns`` and the overlay images).
        sink: where the messages go; ``put`` gets the output time ``t_ros_ns`` for every
            topic (the log time of a bag).
    """
    t = int(output.t_ros_ns)
    f = sink.downsample
    if sink.wants("flow"):
        sink.put("flow", t, sink.image(flow_fields(downsample_flow(output.flow, f)), t))
    sink.flow_sent(output)
    if sink.wants("tracks"):
        sink.put("tracks", t, make_track_cloud(sink.factory, output.tracks, t, sink.frame_id))
    if sink.wants("tracks_markers"):
        sink.put("tracks_markers", t, sink.build_markers(
            output.tracks, t, sink.frame_id, history=output.history,
            scale=float(sink.marker_scale)))
    for name in RGB_OUTPUTS:
        img = getattr(output, name)
        if img is not None and sink.wants(name):
            sink.put(name, t, sink.image(image_fields(downsample_rgb(img, f), "rgb8"), t))
    if output.mask is not None and sink.wants("motion_mask"):
        # stamped with the time the mask describes; sent (and logged in a bag) at the output time
        t_mask = int(output.mask_t_ros_ns or t)
        sink.put("motion_mask", t, sink.image(mask_fields(downsample_mask(output.mask, f)),
                                               t_mask))
