<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for point clouds between processes on one host (salsa_ros).
  Fast DDS's default shared-memory segment (about 0.5 MB) is smaller than a LiDAR cloud, so
  clouds fall back to fragmented UDP, where one lost fragment costs a retransmission round.
  A 16 MB segment carries whole clouds through shared memory; UDPv4 stays for discovery and
  for peers on other hosts. Used by loop_node, `salsa play` and the test probe when neither
  FASTRTPS_DEFAULT_PROFILES_FILE nor FASTDDS_DEFAULT_PROFILES_FILE is set (salsa_ros.dds_profile).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>salsa_shm_16mb</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>salsa_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="salsa_large_data" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>salsa_shm_16mb</transport_id>
        <transport_id>salsa_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
