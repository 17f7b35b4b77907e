<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS transports for teto_ros on one machine: shared memory with a 64 MB segment (the
  default is 512 KB), plus UDPv4 for other hosts. Why: a 640x480 ~/flow image is 2.4 MB
  (1280x720: 7.4 MB) and a 5 M events/s camera sends ~10 MB/s in 1 ms packets; with the
  512 KB default the writer's segment fills up, samples are fragmented and delayed, and
  best-effort event packets are lost. Measured with `python -m teto_ros.nodes.live_bench`
  (docs/nodes.md): 640x480 at 5 M events/s went from ~200 lost packets and 90 ms median
  latency to 0 lost and ~60 ms.
  Use: export FASTDDS_DEFAULT_PROFILES_FILE=<this file> for the processes that publish
  (the event driver and tracker_node); the launch files pass it to tracker_node
  (launch argument dds_profile). Ignored by other RMW implementations.
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>teto_shm</transport_id>
        <type>SHM</type>
        <segment_size>67108864</segment_size>
        <maxMessageSize>16777216</maxMessageSize>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>teto_udp</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="teto_ros_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>teto_shm</transport_id>
          <transport_id>teto_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
