<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for wing_inspection (see shared/design/ROS_WHEELS.md):
     the default 512 KiB shared-memory segment silently drops best-effort messages above ~512 KiB
     and makes reliable 12 MP images slow; a 256 MiB segment plus loopback-only UDP fixes both.
     Passed as FASTRTPS_DEFAULT_PROFILES_FILE (Fast DDS 2.14 ignores the FASTDDS_ spelling). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>wing_shm</transport_id>
      <type>SHM</type>
      <segment_size>268435456</segment_size>
      <port_queue_capacity>4096</port_queue_capacity>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>wing_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="wing_inspection_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>wing_shm</transport_id>
        <transport_id>wing_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
