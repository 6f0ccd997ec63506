<?xml version="1.0" encoding="UTF-8" ?>
<!--
  A Fast DDS profile for raw camera frames between processes of one computer (docs/sources.md,
  "What frames through ROS 2 cost"): a shared-memory segment that holds whole 1280x800 bgr8
  frames (3 MB; Fast DDS's default segment is 512 KB, so such a frame goes as ~47 UDP fragments
  and best effort loses the whole frame when one fragment is lost) and 4 MB UDP socket buffers
  for what goes between computers. Measured by bench/ros2cost.py (which uses this file): with it,
  5 cameras x 10 Hz raw arrived whole on 2 cores; with the defaults they did not.

  Use it for every process of the robot that takes part (the camera drivers and edge run alike):
    export FASTDDS_DEFAULT_PROFILES_FILE=/path/to/fastdds_shm.xml    (Fast DDS 3: Jazzy and later)
    export FASTRTPS_DEFAULT_PROFILES_FILE=/path/to/fastdds_shm.xml   (Fast DDS 2: Humble, Iron)
  Its path in an installed runtime: python -c "from edge.config import fastdds_profile_path as p; print(p())"
  Each DDS participant (one per ROS 2 context: a camera driver, the ros2 source, the outputs)
  maps a segment of segment_size bytes in /dev/shm, filled as frames pass: give /dev/shm room
  (a container's default of 64 MB is two segments).
  UDP buffers above the kernel's net.core.rmem_max / wmem_max are capped by it.
-->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>shm_large</transport_id>
        <type>SHM</type>
        <segment_size>33554432</segment_size>
        <maxMessageSize>4194304</maxMessageSize>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>udp_large</transport_id>
        <type>UDPv4</type>
        <sendBufferSize>4194304</sendBufferSize>
        <receiveBufferSize>4194304</receiveBufferSize>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="earlap_large_frames" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>shm_large</transport_id>
          <transport_id>udp_large</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
