<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile that keeps all DDS traffic on this machine: a shared-memory transport large
  enough for 640x512 rgb8 frames (983 KB; 16 MB segment) plus UDPv4 restricted to 127.0.0.1, and
  no builtin transports. Select it with FASTRTPS_DEFAULT_PROFILES_FILE=<this file> together with
  ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a ROS_DOMAIN_ID.
  To run the node on a drone's network instead, use a profile whose interfaceWhiteList names that
  network's interface address (see README, "DDS").
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>pv_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>pv_udp_loopback</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="pv_loopback_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>pv_shm</transport_id>
        <transport_id>pv_udp_loopback</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
