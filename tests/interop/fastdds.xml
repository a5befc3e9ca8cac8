<?xml version="1.0" encoding="UTF-8" ?>
<!-- The rclpy side of the interop test (Fast DDS): UDP only, with 4 MB socket buffers (the
     host's net.core.rmem_max), as for any camera driver's images. The daemon sends each image
     in bursts of 64 KB datagrams over loopback; with the default receive buffer (212 KB) a burst
     overflows it and the reliable writer spends its time repairing. -->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>udp_large_buffers</transport_id>
        <type>UDPv4</type>
        <receiveBufferSize>4194304</receiveBufferSize>
        <sendBufferSize>4194304</sendBufferSize>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="gelstereo_interop" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>udp_large_buffers</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
